# E4A depth: how many times the Observer/Refiner U-Nets halve the 4-D volume (paper: 3).
name: downsample_depth
description: E4A downsample layers 1..4 (ResNet18)
preset: paper-r18
budget: {epochs: 24}
seeds: [2]
resources: {workers: 4, gpus_per_worker: 1, cpus_per_worker: 4}
reference: ds3
variants:
  - {name: ds1, label: 1 layer, set: {model.downsample_layers: 1}}
  - {name: ds2, label: 2 layers, set: {model.downsample_layers: 2}}
  - {name: ds3, label: 3 layers (paper), set: {model.downsample_layers: 3}}
  - {name: ds4, label: 4 layers, set: {model.downsample_layers: 4}}

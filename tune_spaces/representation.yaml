# Paper Table "Comparisons with different representation styles" (nuScenes, ResNet18, linear
# forecaster: the E4A row's 67 M / 1737 G is the w/o-Forecaster model).
name: representation
description: Observer/Refiner representation style (BEV, TPV, E4A)
preset: paper-r18
set: {model.forecaster: linear}
budget: {epochs: 24}
seeds: [2]
resources: {workers: 4, gpus_per_worker: 1, cpus_per_worker: 4}
reference: e4a
variants:
  - name: bev
    label: BEV
    set: {model.representation: bev}
    paper: {params_m: 102, macs_g: 1370, iou_f_pooled: 26.50}
  - name: tpv
    label: TPV
    set: {model.representation: tpv}
    paper: {params_m: 181, macs_g: 1574, iou_f_pooled: 26.96}
  - name: e4a
    label: E4A
    set: {model.representation: e4a}
    paper: {params_m: 67, macs_g: 1737, iou_f_pooled: 27.50}

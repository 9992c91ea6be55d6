# Forecaster variants: the paper's conditional forecaster, a single linear layer (the
# "w/o Forecaster" row) and the conditional forecaster with temporal attention on its condition.
name: forecaster
description: Forecaster variants (ResNet18)
preset: paper-r18
budget: {epochs: 24}
seeds: [2]
resources: {workers: 4, gpus_per_worker: 1, cpus_per_worker: 4}
reference: conditional
variants:
  - name: conditional
    label: conditional (paper)
    set: {model.forecaster: conditional}
    paper: {iou_f_pooled: 28.24}
  - name: linear
    label: linear (w/o Forecaster)
    set: {model.forecaster: linear}
    paper: {iou_f_pooled: 27.50}
  - name: conditional-ta
    label: conditional + TA
    set: {model.forecaster: conditional_ta}

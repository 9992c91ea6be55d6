# Paper Table "Effectiveness of each component" (nuScenes, inflated GMO, ResNet18, ~IoU_f).
name: components
description: Observer / Forecaster / Refiner ablation of OccProphet (ResNet18)
preset: paper-r18
budget: {epochs: 24}            # the official schedule: 24 epochs, 4 GPUs x 1 sample
seeds: [2]                      # train.seed of each repeat (the official seed is 2)
resources: {workers: 4, gpus_per_worker: 1, cpus_per_worker: 4}
reference: full                 # the delta column compares every row with this one
variants:
  - name: full
    label: OccProphet
    paper: {iou_f_pooled: 28.24}
  - name: no-observer
    label: w/o Observer
    set: {model.observer: false}
    paper: {iou_f_pooled: 27.25}
  - name: no-forecaster
    label: w/o Forecaster
    set: {model.forecaster: linear}      # a single linear layer predicts the future slots
    paper: {iou_f_pooled: 27.50}
  - name: no-refiner
    label: w/o Refiner
    set: {model.refiner: false}
    paper: {iou_f_pooled: 27.44}
  - name: no-all
    label: w/o All
    set: {model.observer: false, model.forecaster: linear, model.refiner: false}
    paper: {iou_f_pooled: 26.07}

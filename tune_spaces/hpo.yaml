# Hyperparameter search around the ResNet18 configuration: Optuna's TPE proposes, ASHA stops
# trials whose ~IoU_f lags at a validation point (one Tune iteration = one validation).
name: hpo
description: lr / weight decay / width / window search with Optuna + ASHA (ResNet18)
preset: paper-r18
set: {train.val_every: 0}        # validate (and let ASHA decide) once per epoch
budget: {epochs: 24}
seeds: [2]
resources: {workers: 4, gpus_per_worker: 1, cpus_per_worker: 4}
search:
  algorithm: optuna
  num_samples: 16
  seed: 0
  scheduler: asha
  grace_period: 4                # epochs before the first cut
  reduction_factor: 2
space:
  train.lr: {loguniform: [1.0e-4, 1.0e-3]}
  train.weight_decay: {loguniform: [1.0e-3, 1.0e-1]}
  model.voxel_channels: {choice: [16, 32, 48]}
  model.window_size: {choice: [5, 7]}

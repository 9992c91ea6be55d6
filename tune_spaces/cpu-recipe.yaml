# How the CPU recipe of the cpu-* presets was found: a ladder from the official recipe to ours, each
# row one change, trained for a few minutes on the (denser) synthetic world and scored on held-out
# sequences; the flow-weight rows were tried and not taken (docs/cpu-recipe.md).
# Run:  occprophet sweep tune_spaces/cpu-recipe.yaml
name: cpu-recipe
description: CPU training recipe ladder, official -> ours (cpu-smoke, synthetic world)
preset: cpu-smoke
set: {data.train_sequences: 400, data.val_sequences: 40, train.val_limit: 40, train.val_every: 100,
      data.synthetic_density: 2.0, loss.depth_weight: 3.0}
budget: {max_steps: 200}
seeds: [2]
resources: {workers: 1, cpus_per_worker: 1}
reference: recipe
variants:
  - name: official
    label: official (BatchNorm, lr 3e-4, trunk x0.1, class weight 5)
    set: {model.voxel_norm: batch, train.lr: 3.0e-4, train.backbone_lr_mult: 0.1,
          train.lr_schedule: cosine-epoch, loss.class_weight: 5.0}
  - name: groupnorm
    label: + GroupNorm in the voxel part
    set: {train.lr: 3.0e-4, train.backbone_lr_mult: 0.1, train.lr_schedule: cosine-epoch,
          loss.class_weight: 5.0}
  - name: high-lr
    label: + lr 4e-3 everywhere, per-step cosine
    set: {loss.class_weight: 5.0}
  - name: recipe
    label: + class weight 20 (the cpu-* recipe)
  - name: no-depth
    label: recipe without depth supervision
    set: {loss.depth_weight: 0.0}
  - name: flow-x10
    label: recipe + flow weight x10 (0.5)
    set: {loss.flow_weight: 0.5}
  - name: flow-x40
    label: recipe + flow weight x40 (2.0)
    set: {loss.flow_weight: 2.0}

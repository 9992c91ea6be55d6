description: >
  The world-model setting on the cpu-demo world: the observed frames' ground-truth occupancy in
  (model.input occupancy: no image side, no depth loss), future occupancy and flow out.  Same
  world, label grid and held-out sequences as cpu-demo (so the baselines are the same numbers);
  the feature grid is the label grid (feature_stride 1: no images to pay for).  Isolates the voxel
  part (Observer -> Forecaster -> Refiner): here it must learn motion, or it has a bug.
base: cpu-demo
grid: {feature_stride: 1}
model: {input: occupancy}
# class weight 20 -> 2: ending low keeps uncertain future voxels free; starting low (5) left one
# seed in five all-free (measured: docs/world-model.md, "The class weight now starts at 20")
loss: {depth_weight: 0.0, class_weight: 20.0, class_weight_final: 2.0}
# 2 workers x 350 steps (~1.6 s a step on 2 cores) plus validations: ~10 min of training
data: {train_sequences: 700}

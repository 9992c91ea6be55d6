description: >
  The world-model setting on the cpu-demo world: the observed frames' ground-truth occupancy in
  (model.input occupancy: no image side, no depth loss), future occupancy and flow out.  Same
  world, label grid and held-out sequences as cpu-demo (so the baselines are the same numbers);
  the feature grid is the label grid (feature_stride 1: no images to pay for).  Isolates the voxel
  part (Observer -> Forecaster -> Refiner): here it must learn motion, or it has a bug.
base: cpu-demo
grid: {feature_stride: 1}
model: {input: occupancy}
# class weight 20 -> 2.  It ends low (400 steps: ~IoU_f 36.0 at 5 -> 2 against 29.1 at cpu-demo's
# 20 -> 10: the present is given, so a high final weight only paints every uncertain future
# voxel) and starts high: at 5 one seed in five stayed all-free (300-step sweep), its GMO logit
# at most equal to the free one at every GMO voxel from step ~25 on (the head's GMO-voting
# channels off or outvoted there; a tie goes to free), a minimum a short run does not leave.
# 20 -> 2 leaves it on that seed and scores the same on another (300 steps, 40 held-out
# sequences: 34.61 and 35.03 against 0.01 and 34.78)
loss: {depth_weight: 0.0, class_weight: 20.0, class_weight_final: 2.0}
# 2 workers x 350 steps (~1.6 s a step on 2 cores) plus validations: ~10 min of training
data: {train_sequences: 700}

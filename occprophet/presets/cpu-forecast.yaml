description: >
  The world-model setting on the cpu-demo world: the observed frames' ground-truth occupancy in
  (model.input occupancy: no image side, no depth loss), future occupancy and flow out.  Same
  world, label grid and held-out sequences as cpu-demo (so the baselines are the same numbers);
  the feature grid is the label grid (feature_stride 1: no images to pay for).  Isolates the voxel
  part (Observer -> Forecaster -> Refiner): here it must learn motion, or it has a bug.
base: cpu-demo
grid: {feature_stride: 1}
model: {input: occupancy}
loss: {depth_weight: 0.0}

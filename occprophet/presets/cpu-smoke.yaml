description: >
  Tiny, for tests: the full architecture with every width shrunk; a train step takes about a second on one core.
base: paper-nuscenes
grid: {lower: [-12.8, -12.8, -2.0], upper: [12.8, 12.8, 4.4], label_voxel: 0.8, feature_stride: 2}
cameras: {image_size: [32, 64]}
model:
  backbone: r18
  fpn_channels: 8
  image_stride: 8
  depth_start: 1.0
  depth_stop: 25.0
  depth_step: 2.0
  depth_mid_channels: 16
  lift_channels: 8
  voxel_channels: 8
  window_size: 4
  channels_per_head: 8
  ocfnet_channels: 8
  ocfnet_fpn_channels: 12
data: {dataset: synthetic, train_sequences: 64, val_sequences: 16, num_workers: 0}
train: {warmup_iters: 10, epochs: 1}

description: >
  Small enough to train on 2 CPU cores in minutes, large enough to learn: 64x128 images, ResNet18,
  a 51.2 m x 51.2 m x 6.4 m world with 0.8 m labels and 1.6 m features, C=8
  (a train step takes ~1.4 s on one core).
base: paper-nuscenes
grid: {lower: [-25.6, -25.6, -2.0], upper: [25.6, 25.6, 4.4], label_voxel: 0.8, feature_stride: 2}
cameras: {image_size: [64, 128]}
model:
  backbone: r18
  fpn_channels: 16
  image_stride: 8
  depth_start: 1.0
  depth_stop: 33.0
  depth_step: 1.0
  depth_mid_channels: 32
  lift_channels: 16
  voxel_channels: 8
  window_size: 4
  channels_per_head: 8
  ocfnet_channels: 16
  ocfnet_fpn_channels: 48
data: {dataset: synthetic, train_sequences: 400, val_sequences: 100, num_workers: 1}
# 2 workers x 200 steps per epoch; 2 epochs take ~15 min on 2 cores
train: {batch_size: 1, warmup_iters: 50, epochs: 2, val_every: 100, val_limit: 40, log_every: 10}

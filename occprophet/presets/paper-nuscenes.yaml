description: >
  OccProphet main configuration on nuScenes (inflated GMO): ResNet34 + DCN + GCNet context blocks,
  6 cameras at 448x800, 112 depth bins, 128x128x10 feature grid (0.8 m), 512x512x40 labels (0.2 m), C=32.
grid: {lower: [-51.2, -51.2, -5.0], upper: [51.2, 51.2, 3.0], label_voxel: 0.2, feature_stride: 4}
cameras: {image_size: [448, 800]}
model:
  architecture: occprophet
  backbone: r34-dcn-gc
  fpn_channels: 128
  image_stride: 16
  depth_start: 2.0
  depth_stop: 58.0
  depth_step: 0.5
  depth_mid_channels: 512
  lift_channels: 64
  voxel_channels: 32
  representation: e4a
  downsample_layers: 3
  window_size: 7
  channels_per_head: 32
  past_frames: 3
  future_frames: 4
  num_classes: 2
data: {dataset: nuscenes, task: inflated-gmo, frame_rate_hz: 2.0, train_sequences: 23930, val_sequences: 5119}
train: {batch_size: 1, lr: 3.0e-4, weight_decay: 0.01, epochs: 24, warmup_iters: 500, grad_clip: 35.0, seed: 2}

description: >
  Cam4DOcc's OCFNet baseline: ResNet50 at 896x1600, the same DepthNet/LSS lift, then a 3-D ResNet voxel
  encoder, predictor blocks, 3-D FPN and multi-level heads (two copies: occupancy and flow).
base: paper-nuscenes
cameras: {image_size: [896, 1600]}
model: {architecture: ocfnet, backbone: r50}

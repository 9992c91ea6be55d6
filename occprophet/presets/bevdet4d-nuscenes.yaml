description: >
  The paper's Table 1 row BEVDet4D as a forecaster: the paper-nuscenes image side on ResNet50 (the
  lift's voxels summed over height into a BEV per frame), the frames aligned to the present and
  concatenated, a 2-D ResNet BEV encoder + FPN-LSS neck, a channel-to-height head (T' x Z x K).
base: paper-nuscenes
model: {architecture: bevdet4d, backbone: r50}

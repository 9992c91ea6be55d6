description: >
  Ablation base of the paper: the main configuration with a plain ResNet18 (no DCN, no context blocks).
base: paper-nuscenes
model: {backbone: r18}

description: OccProphet on Lyft-Level5 (inflated GMO, 5 Hz key frames so the 4 future frames span 0.8 s).
base: paper-nuscenes
data: {dataset: lyft, frame_rate_hz: 5.0, train_sequences: 15720, val_sequences: 5880}

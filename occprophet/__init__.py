"""OccProphet: camera-only 4D occupancy forecasting as a Ray-distributed training service."""

__version__ = "0.1.0"

"""Models: OccProphet and the OCFNet baseline behind one builder."""

from .occprophet import OccupancyForecaster, build_model
from .variants import REPRESENTATIONS

__all__ = ["REPRESENTATIONS", "OccupancyForecaster", "build_model"]

"""Models: OccProphet and the OCFNet baseline behind one builder."""

from .occprophet import OccupancyForecastModel, build_model
from .variants import REPRESENTATIONS

__all__ = ["REPRESENTATIONS", "OccupancyForecastModel", "build_model"]

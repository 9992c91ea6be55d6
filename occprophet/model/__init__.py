"""Models: OccProphet and the OCFNet baseline behind one builder."""

from .occprophet import OccupancyForecaster, build_model
from .variants import COMPONENT_VARIANTS, REPRESENTATIONS

__all__ = ["COMPONENT_VARIANTS", "REPRESENTATIONS", "OccupancyForecaster", "build_model"]

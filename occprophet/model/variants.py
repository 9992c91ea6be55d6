"""The variants the paper's ablation tables sweep, as data.

``REPRESENTATIONS`` maps ``model.representation`` to the module family used for the Observer and
the Refiner.  Sweeps and tests refer to these names; nothing else spells them out.  (The rows of
the component table are the sweep spec ``tune_spaces/components.yaml``; as overrides:
``occprophet.sweep.spec.COMPONENT_VARIANTS``.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import get_args

from torch import nn

from ..config import ModelConfig, Representation
from .e4a import make_e4a_factory
from .styles import make_bev_factory, make_tpv_factory

#: paper Table "representation styles" (R18 + linear forecaster): bev / tpv / e4a
REPRESENTATIONS: dict[str, Callable[..., Callable[[int, int], nn.Module]]] = {
    "e4a": make_e4a_factory,
    "bev": make_bev_factory,
    "tpv": make_tpv_factory,
}
assert set(REPRESENTATIONS) == set(get_args(Representation)), \
    "config.Representation and the styles built here disagree"


def representation_factory(m: ModelConfig, feature_shape: tuple[int, int, int],
                           ) -> Callable[[int, int], nn.Module]:
    """``factory(in_channels, timesteps)`` for the configured representation style (the planar
    styles fold one grid axis into channels, so every factory is given the feature grid)."""
    return REPRESENTATIONS[m.representation](**m.representation_args, feature_shape=feature_shape)

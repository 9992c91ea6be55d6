"""Two-stage training: a model's voxel part initialised from another run's checkpoint.

Stage 1 trains the voxel part in the world-model setting (``model.input: occupancy``: F_motion
from the observed frames' ground truth); stage 2 builds a camera model with ``model.voxel_init``
naming a stage-1 checkpoint directory (``state.pt`` or ``weights.pt`` + ``meta.json``, as
training writes them), copies in every ``voxel_net.*`` tensor whose name and shape match, and
trains the whole model: the image side learns to produce the F_motion the forecaster reads.

The tensors that read F_motion itself (each branch's first conv) see num_classes + 6 channels
with occupancy in and lift_channels + 6 with cameras: they keep their fresh init.  Convolution
weights load across feature grids, but the voxel part has only learnt motion at the grid it was
trained on: run stage 1 at the camera preset's feature grid (for cpu-demo:
``--preset cpu-forecast --set grid.feature_stride=2``).  Nothing is frozen: this is an init.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from ..config import Config, GridConfig
from ..storage import is_uri, local_copy
from .errors import CheckpointError
from .checkpoint import architecture_diff, read_checkpoint, read_checkpoint_meta

VOXEL_PREFIX = "voxel_net."

Shape = tuple[int, ...]


@dataclass(frozen=True)
class VoxelInit:
    """What :func:`init_voxel_net` did: the tensors copied in, those that kept their fresh init
    (name, checkpoint shape, model shape; None where one side has no such tensor)."""

    source: str
    step: int | None
    source_input: str | None
    loaded: tuple[str, ...]
    skipped: tuple[tuple[str, Shape | None, Shape | None], ...]
    grid_note: str | None = None

    def lines(self) -> list[str]:
        """The progress lines training prints (one per skipped tensor)."""
        theirs = len(self.loaded) + sum(shape is not None for _, shape, _ in self.skipped)
        head = (f"model.voxel_init: loaded {len(self.loaded)} of the {theirs} voxel_net tensors of "
                f"{self.source} (step {self.step}, input {self.source_input})")
        lines = [head + (f"; skipped {len(self.skipped)}, fresh init kept (name: checkpoint "
                         f"shape vs model shape):" if self.skipped else "")]
        lines += [f"  {name}: checkpoint {_shape(theirs)} vs model {_shape(mine)}"
                  for name, theirs, mine in self.skipped]
        if self.grid_note:
            lines.append(f"  warning: {self.grid_note}")
        return lines


def _shape(shape: Shape | None) -> str:
    return "(absent)" if shape is None else f"({', '.join(map(str, shape))})"


def voxel_mismatch(meta: dict[str, Any], cfg: Config) -> list[str]:
    """``"model.KEY: checkpoint A vs config B"`` for each voxel-part key on which the checkpoint's
    meta and ``cfg`` differ."""
    return architecture_diff(meta, cfg, tuple(f"model.{k}" for k in cfg.model.voxel_part_fields))


def _grid_note(meta: dict[str, Any], cfg: Config) -> str | None:
    try:
        theirs = GridConfig.model_validate(meta["config"]["grid"]).feature_shape
    except (KeyError, TypeError, ValueError):
        return None
    mine = cfg.grid.feature_shape
    if theirs == mine:
        return None
    return (f"feature grid {theirs} in the checkpoint vs {mine} here: the weights load, but the "
            f"voxel part learnt motion at its own grid (train stage 1 at this feature grid)")


def _check(meta: dict[str, Any], cfg: Config, source: str) -> None:
    diff = voxel_mismatch(meta, cfg)
    if diff:
        raise CheckpointError(f"model.voxel_init: checkpoint {source} has another voxel part than "
                              f"this model ({', '.join(diff)})")


def check_voxel_init(cfg: Config) -> None:
    """Driver-side check of ``model.voxel_init`` (a local one; a URI is read by the workers):
    the directory is a checkpoint and its voxel part is this config's.  Weights are not read."""
    source = cfg.model.voxel_init
    if source is None or is_uri(source):
        return
    try:
        meta, _ = read_checkpoint_meta(source)
    except CheckpointError as err:
        raise CheckpointError(f"model.voxel_init: {err}") from None
    _check(meta, cfg, source)


def init_voxel_net(model: nn.Module, cfg: Config) -> VoxelInit | None:
    """Copy the ``model.voxel_init`` checkpoint's ``voxel_net.*`` tensors of matching name and
    shape into ``model`` (built from ``cfg``); None without ``voxel_init``.

    :class:`CheckpointError` naming the path when it is no checkpoint, when its voxel part is
    another network (each differing key with both values), or when no tensor fits.
    """
    source = cfg.model.voxel_init
    if source is None:
        return None
    with local_copy(source) as local:
        try:
            meta, state = read_checkpoint(local)
        except CheckpointError as err:
            message = str(err).replace(str(local), source)
            raise CheckpointError(f"model.voxel_init: {message}") from None
    _check(meta, cfg, source)
    theirs = {k: v for k, v in state["model"].items() if k.startswith(VOXEL_PREFIX)}
    mine = {k: v for k, v in model.state_dict().items() if k.startswith(VOXEL_PREFIX)}
    fits = {k: v for k, v in theirs.items() if k in mine and mine[k].shape == v.shape}
    if not fits:
        raise CheckpointError(f"model.voxel_init: checkpoint {source} holds no voxel_net tensor of "
                              f"this model's names and shapes ({len(theirs)} voxel_net tensors, "
                              f"{len(mine)} in the model)")
    skipped = [(k, tuple(v.shape), tuple(mine[k].shape) if k in mine else None)
               for k, v in theirs.items() if k not in fits]
    skipped += [(k, None, tuple(v.shape)) for k, v in mine.items() if k not in theirs]
    result = model.load_state_dict(fits, strict=False)
    assert not result.unexpected_keys, result.unexpected_keys  # fits holds the model's own names
    source_cfg = meta.get("config", {}).get("model", {})
    return VoxelInit(source=str(Path(source)) if not is_uri(source) else source,
                     step=meta.get("step"), source_input=source_cfg.get("input", "cameras"),
                     loaded=tuple(fits), skipped=tuple(skipped), grid_note=_grid_note(meta, cfg))

"""Checkpoint directories: what they hold, and reading one (training, evaluation, two-stage init).

A full training checkpoint holds ``state.pt`` + ``meta.json``; a weights-only one (the MLflow
``best_checkpoint`` artifact) ``weights.pt`` + ``meta.json``.  The meta records the
architecture fingerprint (the ``grid`` / ``cameras`` / ``model`` keys the weights depend on)
that refuses loading into another network.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from ..config import Config
from .errors import CheckpointError

CHECKPOINT_FORMAT = 1
STATE_FILE, WEIGHTS_FILE, META_FILE = "state.pt", "weights.pt", "meta.json"
#: config groups a checkpoint's weights depend on; the rest (lr, steps, data size...) may change
_ARCHITECTURE_GROUPS = ("grid", "cameras", "model")
#: keys of those groups that set where the initial weights come from, not what the network is
_INIT_KEYS = ("model.pretrained", "model.voxel_init")
#: and how the network executes (the same function either way)
_EXECUTION_KEYS = ("model.fast_path",)


def architecture_fingerprint(cfg: Config) -> dict[str, Any]:
    flat = cfg.to_flat_dict()
    return {k: v for k, v in flat.items() if k.split(".")[0] in _ARCHITECTURE_GROUPS
            and k not in _INIT_KEYS + _EXECUTION_KEYS}


def digest(values: dict[str, Any]) -> str:
    return hashlib.sha1(json.dumps(values, sort_keys=True).encode()).hexdigest()[:12]


def read_checkpoint(directory: str | Path, cfg: Config | None = None,
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(meta, state) of a checkpoint directory, checked against ``cfg`` when given.

    A full training checkpoint holds ``state.pt``; a weights-only one (the MLflow
    ``best_checkpoint`` artifact) holds ``weights.pt``, returned as ``{"model": ...}``.
    """
    directory = Path(directory)
    meta, state_path = read_checkpoint_meta(directory)
    if cfg is not None:
        diff = architecture_diff(meta, cfg)
        if diff:
            raise CheckpointError(f"checkpoint {directory} was made with a different architecture "
                                  f"({', '.join(diff[:6])}{', ...' if len(diff) > 6 else ''})")
    try:
        state = torch.load(state_path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises many types for truncated/corrupt files
        raise CheckpointError(f"checkpoint state {state_path} is unreadable "
                              f"({type(err).__name__}: {err})") from err
    if state_path.name == WEIGHTS_FILE:
        state = {"model": state}
    return meta, state


def checkpoint_architecture(meta: dict[str, Any]) -> dict[str, Any]:
    """The architecture fingerprint a checkpoint's meta records.  An option added after the
    checkpoint was made is absent from it: the code that made it behaved as its default does."""
    return {**architecture_fingerprint(Config()), **meta.get("architecture", {})}


def architecture_diff(meta: dict[str, Any], cfg: Config,
                      keys: tuple[str, ...] | None = None) -> list[str]:
    """``"KEY: checkpoint A vs config B"`` for each architecture key (``keys``, in that order;
    default: every key, sorted) on which the checkpoint's meta and ``cfg`` differ."""
    mine, theirs = architecture_fingerprint(cfg), checkpoint_architecture(meta)
    keys = sorted(set(mine) | set(theirs)) if keys is None else keys
    return [f"{k}: checkpoint {theirs.get(k)!r} vs config {mine.get(k)!r}"
            for k in keys if mine.get(k) != theirs.get(k)]


def read_checkpoint_meta(directory: str | Path) -> tuple[dict[str, Any], Path]:
    """(meta, path of ``state.pt`` or ``weights.pt``) of a checkpoint directory, its weights
    unread; :class:`CheckpointError` naming the directory when it is none."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint {directory} does not exist (expected a directory with "
                              f"{META_FILE} and {STATE_FILE} or {WEIGHTS_FILE})")
    meta_path = directory / META_FILE
    state_path = next((directory / f for f in (STATE_FILE, WEIGHTS_FILE)
                       if (directory / f).is_file()), None)
    if not meta_path.is_file() or state_path is None:
        missing = META_FILE if not meta_path.is_file() else f"{STATE_FILE} / {WEIGHTS_FILE}"
        raise CheckpointError(f"checkpoint {directory} is incomplete: {missing} is missing")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint metadata {meta_path} is unreadable: {err}") from err
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {directory} has format {meta.get('format')!r}; "
                              f"this version reads format {CHECKPOINT_FORMAT}")
    return meta, state_path


def write_meta(directory: Path, cfg: Config, step: int, epoch: int, world_size: int,
               extra_meta: dict[str, Any] | None = None) -> None:
    """``meta.json`` of a checkpoint: where the run was, its architecture, its whole config."""
    fingerprint = architecture_fingerprint(cfg)
    meta = {"format": CHECKPOINT_FORMAT, "step": step, "epoch": epoch, "preset": cfg.preset,
            "world_size": world_size, "architecture_digest": digest(fingerprint),
            "architecture": fingerprint, "config": cfg.model_dump(mode="json"),
            **(extra_meta or {})}
    (Path(directory) / META_FILE).write_text(json.dumps(meta, indent=1))

"""Data: the batch contract, the synthetic world, the Cam4DOcc readers, samplers."""

from __future__ import annotations

from torch.utils.data import Dataset

from ..config import Config
from .batch import collate

__all__ = ["build_dataset", "collate"]


def build_dataset(cfg: Config, split: str) -> Dataset:
    """The dataset ``cfg.data.dataset`` names, for ``split`` ("train" or "val")."""
    if cfg.data.dataset == "synthetic":
        from .synthetic import SyntheticDataset
        return SyntheticDataset(cfg, split=split)
    from .cam4docc.dataset import Cam4DOccDataset
    return Cam4DOccDataset(cfg, split=split)


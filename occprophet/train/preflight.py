"""Driver-side checks before Ray starts: what is wrong on the driver is wrong on every worker.

A missing data root or file, an unreadable label or a config value the dataset refuses would
otherwise surface in every worker after Ray started (tens of seconds), and Ray Train would
restart the workers on an error that no restart can cure.  Here it is one exception on the
driver, which the CLI prints in one line (exit 2).
"""

from __future__ import annotations

from ..config import Config


def check_batches_per_worker(sequences: int, workers: int, batch_size: int) -> None:
    """ValueError when the train split cannot give each of ``workers`` one batch."""
    if sequences // workers < batch_size:
        raise ValueError(f"train split has {sequences} sequences: fewer than "
                         f"train.batch_size={batch_size} per worker for {workers} worker(s)")


def check_data(cfg: Config, workers: int = 1) -> None:
    """Open both splits as the workers will; for a dataset on disk also read its first window;
    the train split must give each of ``workers`` a batch.

    The synthetic world has no files, so opening it is all there is to check (and cheap); a
    Cam4DOcc dataset opens its info pickles here and reads one window's labels and images.
    """
    from ..data import build_dataset

    for split in ("train", "val"):
        dataset = build_dataset(cfg, split)
        if cfg.data.dataset != "synthetic" and len(dataset):
            dataset[0]
        if split == "train":
            check_batches_per_worker(len(dataset), workers, cfg.train.batch_size)


def check_voxel_init(cfg: Config) -> None:
    """``model.voxel_init`` names a checkpoint of this voxel part (a local one; the workers read
    a URI)."""
    from .voxel_init import check_voxel_init as check

    check(cfg)

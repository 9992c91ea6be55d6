"""``data bench``: how fast one single-threaded DataLoader worker makes samples.

Two sources, the ones a training run can read:

- the synthetic world generated on the fly (:func:`occprophet.data.synthetic.bench`), the default;
- a Cam4DOcc-layout directory read back by :class:`~.cam4docc.Cam4DOccDataset` (``data.root``
  set and ``data.dataset`` nuscenes/lyft), e.g. the cache ``occprophet data synth`` writes: JPEG
  decode + resize/crop + normalise of the observed frames, and the label files.

One thread (torch and OpenCV) because a DataLoader worker gets one core; "per worker" figures.
"""

from __future__ import annotations

import time

import cv2
import torch

from ..config import Config


def reader_bench(cfg: Config, n: int = 20, split: str = "train") -> dict:
    """Sequences/second of the Cam4DOcc reader at ``cfg.data.root``, cycling over its windows."""
    from .cam4docc.dataset import Cam4DOccDataset

    threads, cv_threads = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        ds = Cam4DOccDataset(cfg, split)
        if not len(ds):
            raise ValueError(f"{cfg.data.root}: no {split} windows to read")
        stage = {"images": 0.0, "labels": 0.0}

        def timed(name, fn):
            def run(*args, **kwargs):
                t = time.perf_counter()
                try:
                    return fn(*args, **kwargs)
                finally:
                    stage[name] += time.perf_counter() - t
            return run

        # instance attributes shadow the methods that load() calls: the real path, split in stages
        ds._images, ds._labels = timed("images", ds._images), timed("labels", ds._labels)
        ds[0]  # first touch of the files (page cache) is not the steady state
        stage.update(images=0.0, labels=0.0)
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(n):
            ds[i % len(ds)]
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        torch.set_num_threads(threads)
        cv2.setNumThreads(cv_threads)
    h, w = cfg.cameras.image_size
    return {
        "preset": cfg.preset, "source": f"{ds.dataset_name} reader at {cfg.data.root}",
        "windows": len(ds), "sequences": n, "seconds": wall, "sequences_per_s": n / wall,
        "ms_per_sequence": 1e3 * wall / n,
        "cpu_ms_per_sequence": 1e3 * cpu / n, "sequences_per_cpu_s": n / cpu,
        "ms_images": 1e3 * stage["images"] / n, "ms_labels": 1e3 * stage["labels"] / n,
        "ms_other": 1e3 * (wall - stage["images"] - stage["labels"]) / n,
        "augment": ds.augment, "image_size": (h, w), "cameras": cfg.cameras.num_cameras,
        "observed_frames": cfg.model.past_frames, "label_shape": tuple(cfg.grid.label_shape),
    }


def bench(cfg: Config, n: int = 20, split: str = "train") -> dict:
    """The source a run with ``cfg`` would read: the Cam4DOcc reader when ``data.root`` is set
    (and ``data.dataset`` is not synthetic), else the synthetic world."""
    if cfg.data.root is not None and cfg.data.dataset != "synthetic":
        return reader_bench(cfg, n, split)
    from .synthetic import bench as synthetic_bench
    return {"source": "synthetic (generated on the fly)", **synthetic_bench(cfg, n, split)}

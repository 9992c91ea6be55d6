"""The learnability ladder: real training on the synthetic world, scored with the benchmark metric.

1. *memorise*: two fixed training sequences, trained for 280 steps (the loss falls > 10x), must be
   reproduced on those same sequences: IoU_c >= 80 and ~IoU_f >= 60 (measured 83.8 / 80.9 on the
   current code; 88.8 / 86.5 on an earlier one).  The class weight anneals 20 -> 3 (``loss.class_weight_final``): with
   the weight kept at 20 a 240-step run stops at 61 / 65,
   because "occupied" then wins wherever p > 1/21 and every boundary voxel is painted.  Before
   the GroupNorm and schedule fixes this run scored ~2.  If it fails, something on the training
   path (lift, warp, branches, loss, schedule, normalisation) is broken.
2. *generalise*: a short run on fresh sequences must beat the non-learned references on held-out
   sequences: all-free (0) and the static world built from the model's own present frame.

3. *the world-model setting* (``model.input: occupancy``: ground-truth past occupancy in, so the
   voxel part must forecast, not see): memorising a few sequences must reproduce the moving
   agents in the future slots, well above the ground-truth present copied forward and above
   its own frozen past (docs/world-model.md says what held-out runs reach).

They are part of the default run (CI); ``python -m pytest -m learning`` runs only them.  Both run
the real ``TrainRunner`` (the same steps Ray workers run) in-process, on one thread, as measured.
"""

from __future__ import annotations

import pytest
import torch

from occprophet.config import load_config
from occprophet.data import collate
from occprophet.evaluate import gmo_scores, score_sources
from occprophet.metrics import OccupancyMetric
from occprophet.train.steps import TrainRunner

#: world-model memorise budget (calibrated: see the test's docstring)
MEMORISE_FORECAST = {"data.train_sequences": 3, "data.val_sequences": 3, "train.max_steps": 240}
#: memorising 2 sequences: no augmentation in the synthetic world, so each step sees one of them
MEMORISE = {"data.train_sequences": 2, "data.val_sequences": 2, "train.max_steps": 280,
            "loss.class_weight_final": 3.0, "train.figures": False, "data.num_workers": 0}


@pytest.mark.learning
def test_memorise_two_sequences():
    cfg = load_config("cpu-smoke", MEMORISE)
    runner = TrainRunner(cfg)
    samples = [collate([runner.train_set[i]]) for i in range(len(runner.train_set))]
    first = last = None
    for step in range(cfg.train.max_steps):
        stats = runner.train_step(samples[step % len(samples)])
        first = stats["loss_occupancy"] if first is None else first
        last = stats["loss_occupancy"]
    runner.model.eval()
    metric = OccupancyMetric.from_config(cfg)
    with torch.no_grad():
        for batch in samples:
            metric.update_logits(runner.model(batch)["occupancy"], batch["occupancy"])
    scores = gmo_scores(metric)
    print(f"memorise: loss_occupancy {first:.4f} -> {last:.4f}, {scores}")
    assert last < 0.1 * first
    assert scores["iou_c"] >= 80 and scores["iou_f_pooled"] >= 60, scores


@pytest.mark.learning
def test_short_run_beats_the_baselines_on_held_out_sequences():
    cfg = load_config("cpu-smoke", {"data.train_sequences": 400, "data.val_sequences": 40,
                                    "train.max_steps": 200, "train.figures": False,
                                    "data.num_workers": 0, "data.synthetic_density": 2.0,
                                    "loss.depth_weight": 3.0})
    runner = TrainRunner(cfg)
    for _ in range(cfg.train.max_steps):
        runner.train_step(runner.next_batch())
    count, metrics, _ = score_sources(
        cfg, ["model", "static-world-own-present", "all-free"], split="val", model=runner.model)
    scores = {name: gmo_scores(m) for name, m in metrics.items()}
    print(f"generalise on {count} held-out sequences: {scores}")
    model, own_present = scores["model"], scores["static-world-own-present"]
    assert scores["all-free"]["iou_f_pooled"] == 0
    assert model["iou_c"] > 5
    assert model["iou_f_pooled"] > own_present["iou_f_pooled"] > 0


#: the world-model setting at the cpu-smoke size, features at the label grid (as cpu-forecast)
FORECAST = {"model.input": "occupancy", "grid.feature_stride": 1, "train.figures": False,
            "data.num_workers": 0, "data.synthetic_density": 2.0}


@pytest.mark.learning
def test_world_model_memorises_the_motion_of_a_few_sequences():
    """Three training sequences, past labels in: the forecast reproduces where the agents go,
    far above the ground-truth present copied forward (which scores every parked agent), and far
    above the same model fed a frozen past: it is the motion it sees that places them.
    (Measured: ~IoU_f 56.1 against 23.1 for the static world at 240 steps.)"""
    cfg = load_config("cpu-smoke", {**FORECAST, **MEMORISE_FORECAST})
    runner = TrainRunner(cfg)
    samples = [collate([runner.train_set[i]]) for i in range(len(runner.train_set))]
    for step in range(cfg.train.max_steps):
        runner.train_step(samples[step % len(samples)])
    count, metrics, _ = score_sources(cfg, ["model", "model-frozen-past", "oracle-static-world"],
                                      split="train", model=runner.model)
    scores = {name: gmo_scores(m) for name, m in metrics.items()}
    print(f"world model, memorise {count} sequences: {scores}")
    model = scores["model"]
    assert model["iou_c"] >= 80
    assert model["iou_f_pooled"] >= scores["oracle-static-world"]["iou_f_pooled"] + 20, scores
    assert model["iou_f_pooled"] >= scores["model-frozen-past"]["iou_f_pooled"] + 15, scores

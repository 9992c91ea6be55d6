"""Screen a world-model recipe on a small world (docs/world-model.md, "Equal samples").

cpu-forecast on cpu-smoke's 32 x 32 x 8 label grid, 3000 training / 60 held-out sequences; trains
in-process on one thread for STEPS steps (batch 1) and scores the model, its frozen past and the
baselines on the held-out sequences.  Usage:

    python docs/scripts/world_model_screen.py STEPS [key=value ...]
"""

import json
import sys
import time

import torch

from occprophet.config import load_config
from occprophet.evaluate import gmo_scores, score_sources
from occprophet.train.steps import TrainRunner

SMALL_WORLD = ["grid.lower=[-12.8,-12.8,-2.0]", "grid.upper=[12.8,12.8,4.4]",
               "data.train_sequences=3000", "data.val_sequences=60"]
SOURCES = ["model", "model-frozen-past", "static-world-own-present", "constant-velocity"]


def main(steps: int, overrides: list[str]) -> None:
    torch.set_num_threads(1)
    cfg = load_config("cpu-forecast", SMALL_WORLD + overrides + [
        "train.figures=false", "data.num_workers=1", f"train.max_steps={steps}"])
    runner = TrainRunner(cfg)
    start = time.time()
    for step in range(steps):
        stats = runner.train_step(runner.next_batch())
        if step % 100 == 0:
            print(f"step {step} loss {stats['loss']:.4f} {time.time() - start:.0f} s", flush=True)
    train_s = time.time() - start
    _, metrics, _ = score_sources(cfg, SOURCES, "val", model=runner.model)
    scores = {name: {k: round(v, 2) for k, v in gmo_scores(m).items()} for name, m in metrics.items()}
    print(json.dumps({"steps": steps, "train_s": round(train_s), "overrides": overrides, **scores}))


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2:])

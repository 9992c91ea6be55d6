"""Watch a cpu-forecast run leave (or not leave) the all-free start (docs/world-model.md).

Trains in-process on one thread (batch 1) for STEPS steps and, every 25 steps, predicts the batch
it just trained on: the fraction of voxels predicted GMO against the target's, and the largest
GMO probability of any voxel (stuck all-free: exactly 0.500, a tie that goes to free).  Then
scores the model and its frozen past on the first 40 held-out sequences.  Usage:

    python docs/scripts/all_free_probe.py STEPS [key=value ...]
    python docs/scripts/all_free_probe.py 300 train.seed=3 model.observer=false \\
        model.forecaster=linear model.refiner=false loss.class_weight=5
"""

import json
import sys
import time

import torch

from occprophet.config import load_config
from occprophet.evaluate import gmo_scores, score_sources
from occprophet.train.steps import TrainRunner

GMO = 1


def main(steps: int, overrides: list[str]) -> None:
    torch.set_num_threads(1)
    cfg = load_config("cpu-forecast", overrides + [
        "train.figures=false", "data.num_workers=1", f"train.max_steps={steps}",
        "data.val_sequences=40"])
    runner = TrainRunner(cfg)
    start = time.time()
    for step in range(steps):
        batch = runner.next_batch()
        stats = runner.train_step(batch)
        if step % 25 and step != steps - 1:
            continue
        runner.model.eval()
        with torch.no_grad():
            logits = runner.model(batch)["occupancy"]              # (B, T', K, X, Y, Z)
        runner.model.train()
        p_gmo = logits.softmax(2)[:, :, GMO]
        target = batch["occupancy"][:, -logits.shape[1]:]
        print(f"step {step}  loss_occupancy {stats['loss_occupancy']:.4f}  class weight "
              f"{stats.get('class_weight', float('nan')):.2f}  predicted GMO "
              f"{(p_gmo > 0.5).float().mean():.4f}  target GMO {(target == GMO).float().mean():.4f}"
              f"  max p(GMO) {p_gmo.max():.3f}  {time.time() - start:.0f} s", flush=True)
    _, metrics, _ = score_sources(cfg, ["model", "model-frozen-past"], "val", model=runner.model)
    scores = {name: {k: round(v, 2) for k, v in gmo_scores(m).items()}
              for name, m in metrics.items()}
    print(json.dumps({"steps": steps, "overrides": overrides, **scores}))


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2:])

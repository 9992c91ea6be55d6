"""Time a small sweep end to end and split it into training and everything else.

    python docs/scripts/bench_sweep.py                       # components.yaml, 5 trials, cpu-smoke, 2 steps
    python docs/scripts/bench_sweep.py --steps 4 --cpus 2 --out /tmp/bench

Runs the real ``run_sweep`` on an embedded Ray (``--cpus`` CPUs, one worker of 1 CPU per trial,
GPU requests mocked) into a fresh sqlite MLflow store, then reads the child runs back and prints,
per trial, when its MLflow run opened and closed relative to the sweep start, how long its worker
spent in the training loop proper (first step to last report), and the sweep totals: wall time,
the training-loop time summed over trials, and the share of the ``wall x concurrency`` slot time
spent outside the training loop (Ray and Tune start-up, actor and worker-group start, imports,
MLflow, profiling, shutdown).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the checkout: docs/scripts/ -> ../..
sys.path.insert(0, str(ROOT))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", default=str(ROOT / "tune_spaces" / "components.yaml"))
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--cpus", type=int, default=2, help="CPUs of the embedded Ray")
    parser.add_argument("--out", default=None, help="working directory (default: a temp dir)")
    args = parser.parse_args()

    start = time.time()
    from mlflow import MlflowClient

    from occprophet.sweep.run import SweepSettings, run_sweep
    from occprophet.sweep.spec import SweepPlan, load_spec
    from occprophet.train.driver import start_local_ray

    root = Path(args.out or tempfile.mkdtemp(prefix="bench_sweep_"))
    root.mkdir(parents=True, exist_ok=True)
    # a cold profile cache (a first sweep); the embedded Ray's workers inherit it
    os.environ.setdefault("OCCPROPHET_CACHE_DIR", str(root / "cache"))
    uri = f"sqlite:///{root.resolve() / 'mlflow.db'}"
    start_local_ray(args.cpus, resources={"MOCK_GPU": args.cpus}, log_to_driver=False)
    ray_up = time.time()
    plan = SweepPlan(spec=load_spec(args.spec), source=args.spec, preset="cpu-smoke",
                     overrides=["data.train_sequences=8", "data.val_sequences=2",
                                f"train.max_steps={args.steps}", f"train.val_every={args.steps}",
                                "train.log_every=1", "train.figures=false"])
    settings = SweepSettings(storage=str(root / "sweeps"), tracking_uri=uri, workers=1,
                             cpus_per_worker=1, mock_gpu=True, max_failures=0, system_metrics=False)
    summary = run_sweep(plan, settings)
    end = time.time()

    client = MlflowClient(uri)
    parent = client.get_run(summary["parent_run_id"])
    children = client.search_runs([parent.info.experiment_id],
                                  f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    training = 0.0
    print(f"{'trial':28s} {'run open':>9s} {'run close':>9s} {'loop s':>7s}")
    for child in sorted(children, key=lambda c: c.info.start_time):
        history = client.get_metric_history(child.info.run_id, "train/loss")
        step_time = client.get_metric_history(child.info.run_id, "perf/step_time_s")
        stamps = sorted(m.timestamp for m in history)
        # the loop runs from the first step's start (first report minus its step time) to the
        # run's last report; before it: actor/worker start, MLflow, profile; after: shutdown
        first = stamps[0] / 1e3 - (step_time[0].value if step_time else 0.0)
        last = max(m.timestamp for key in ("train/loss", "val/loss")
                   for m in client.get_metric_history(child.info.run_id, key)) / 1e3
        training += last - first
        print(f"{child.info.run_name:28s} {child.info.start_time / 1e3 - start:9.1f} "
              f"{child.info.end_time / 1e3 - start:9.1f} {last - first:7.1f}")
    wall = end - start
    slots = wall * args.cpus  # one trial per CPU at a time
    print(f"sweep: {len(children)} trials, status {summary['status']}")
    print(f"wall {wall:.1f} s (Ray start {ray_up - start:.1f} s); training loops {training:.1f} s "
          f"summed; outside training {100 * (1 - training / slots):.0f} % of {args.cpus} x wall")
    return 0 if summary["status"] == "FINISHED" else 1


if __name__ == "__main__":
    sys.exit(main())

"""``occprophet demo``: the quickstart main job.

Profile the paper configurations, train cpu-demo on Ray Train, and compare its best checkpoint
with the baselines on the same validation sequences (table, curve, ``outputs/demo/summary.json``).
"""

from __future__ import annotations

from collections.abc import Callable

from .config import load_config
from .tracking import download_artifact_dir
from .train.driver import RunSpec

#: the paper's complexity figures, printed next to ours (params M, MACs G)
PAPER_COMPLEXITY = {
    "paper-nuscenes": (82.0, 1985.0),
    "paper-r18 (linear forecaster = paper E4A row)": (67.0, 1737.0),
    "ocfnet-nuscenes": (370.0, 6434.0),
}


#: the wall-clock budget the demo presets' schedules are sized for (cpu-demo: 2 epochs on 2 cores)
DEMO_NOMINAL_MINUTES = 15
#: Ray Train workers of the demo by default: one per CPU core, up to this many
DEMO_MAX_WORKERS = 2


def demo_schedule(cfg, minutes: float, workers: int) -> dict[str, int]:
    """``train.max_steps`` / ``train.val_every`` for a ``minutes`` training budget.

    The resolved schedule (``schedule_steps`` at ``train_sequences // workers`` samples per rank)
    is taken to fill ``DEMO_NOMINAL_MINUTES``: ``max_steps = round(total * minutes / nominal)``,
    and ``val_every`` is chosen so the run validates as often as the nominal one does
    (``ceil(total / val_every)`` times, the last at the final step).  Deterministic: nothing is
    timed.
    """
    import math

    from .train.steps import schedule_steps

    if not minutes > 0:
        raise ValueError(f"--minutes must be > 0, got {minutes}")
    _, total, val_every = schedule_steps(cfg.train, cfg.data.train_sequences // max(workers, 1))
    max_steps = max(1, round(total * minutes / DEMO_NOMINAL_MINUTES))
    validations = max(1, math.ceil(total / val_every))
    return {"max_steps": max_steps, "val_every": max(1, math.ceil(max_steps / validations)),
            "validations": validations, "nominal_steps": total, "nominal_val_every": val_every}


def demo_checkpoint(summary: dict, log: Callable[[str], None]) -> tuple[str, str]:
    """(directory, where it came from) of the run's best weights: the MLflow ``best_checkpoint``
    artifact, else Ray's best checkpoint (tracking degraded)."""
    if summary.get("mlflow_run_id"):
        try:
            path = download_artifact_dir(summary["mlflow_run_id"], "best_checkpoint",
                                         summary["tracking_uri"])
            return path, f"MLflow run {summary['mlflow_run_id']} artifact best_checkpoint"
        except Exception as err:  # noqa: BLE001 - fall back to Ray's copy, say so
            log(f"warning: best_checkpoint artifact not downloaded ({type(err).__name__}: {err})")
    if summary.get("best_checkpoint"):
        return summary["best_checkpoint"], "Ray best checkpoint (no MLflow artifact)"
    raise ValueError("the run has no best checkpoint to evaluate (no validation scored)")


def run_demo(preset: str, overrides: list[str], minutes: float | None, spec: RunSpec,
             log: Callable[[str], None]) -> int:
    """Profile the paper configurations, train ``preset`` on Ray as ``spec`` says and compare the
    best checkpoint with the baselines; ``minutes`` rescales the schedule (:func:`demo_schedule`)."""
    import time
    from pathlib import Path

    import torch
    from mlflow import MlflowClient

    from .evaluate import baseline_lines, compare_with_baselines, format_comparison, save_summary
    from .profiling import cached_profile
    from .metric_keys import SCORE_METRIC
    from .train.steps import load_model
    from .train.driver import check_run, format_summary, train_checked
    from .viz import curve_figure, save_figure

    cfg = load_config(preset, overrides)
    if minutes is not None:
        plan = demo_schedule(cfg, minutes, spec.workers)
        cfg = load_config(preset, overrides + [f"train.max_steps={plan['max_steps']}",
                                                    f"train.val_every={plan['val_every']}"])
    # a bad override, tracking URI or storage fails before anything runs
    spec = check_run(cfg, spec)
    log("== complexity of the paper configurations (meta device, no memory used)")
    rows = [("paper-nuscenes", []), ("paper-r18 (linear forecaster = paper E4A row)",
                                      ["model.forecaster=linear"]), ("ocfnet-nuscenes", [])]
    print(f"{'config':48s} {'params M':>9s} {'paper':>6s} {'MACs G':>8s} {'paper':>6s}")
    for label, sets in rows:
        r = cached_profile(load_config(label.split()[0], sets))
        p_params, p_macs = PAPER_COMPLEXITY[label]
        print(f"{label:48s} {r['params_m']:9.1f} {p_params:6.0f} {r['macs_g']:8.0f} {p_macs:6.0f}")

    if minutes is not None:
        print(f"--minutes {minutes:g}: train.max_steps={plan['max_steps']} "
              f"train.val_every={plan['val_every']} ({plan['validations']} validation(s); the "
              f"schedule's {plan['nominal_steps']} steps, validating every "
              f"{plan['nominal_val_every']}, are sized for {DEMO_NOMINAL_MINUTES} min)")
    log(f"== training {cfg.preset} on the {cfg.data.dataset} world with {spec.workers} Ray worker(s)")
    summary = train_checked(cfg, spec)
    print(format_summary(summary))
    if summary.get("error"):
        return 1

    checkpoint, origin = demo_checkpoint(summary, log)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model, _, meta = load_model(checkpoint, device)
    n = cfg.data.val_sequences
    log(f"== the best checkpoint (step {meta.get('step')}, {origin}) and the baselines on the "
         f"same {n} val sequences, one pass")
    started = time.perf_counter()
    result = compare_with_baselines(cfg, model, limit=n, progress=log, device=device,
                                    prefix=cfg.train.val_limit)
    result.update({"steps": summary.get("steps"), "checkpoint_step": meta.get("step"),
                   "checkpoint": origin, "mlflow_run_id": summary.get("mlflow_run_id"),
                   "minutes": minutes, "train_wall_s": summary.get("wall_s"),
                   "eval_wall_s": round(time.perf_counter() - started, 1)})
    out = Path.cwd() / "outputs" / "demo"
    path = save_summary(result, out / "summary.json")
    print()
    print(format_comparison(result))

    # the curve: in-training validation (first val_limit sequences) against the baselines on the
    # same sequences when the pass took that prefix, else on all N
    curve_block = result.get("at_prefix") or result
    where = (f"the first {curve_block['val_sequences']} val sequences (in-training validation)"
             if "at_prefix" in result else f"{curve_block['val_sequences']} val sequences")
    history, client = [], None
    if summary.get("mlflow_run_id"):
        client = MlflowClient(summary["tracking_uri"])
        history = sorted((m.step, m.value) for m in
                         client.get_metric_history(summary["mlflow_run_id"], SCORE_METRIC))
    curve = curve_figure({"OccProphet ~IoU_f (GMO)": history}, baseline_lines(curve_block),
                         title=f"{cfg.preset}: ~IoU_f GMO on {where}", ylabel="~IoU_f GMO (%)")
    save_figure(curve, out / "curve.png")
    if client is not None:
        client.log_figure(summary["mlflow_run_id"], curve, "demo/curve.png")
    print(f"\nvalidation ~IoU_f GMO on {where}; baselines there: " +
          "  ".join(f"{k} {v:.2f}" for k, v in baseline_lines(curve_block).items()))
    print(f"{'step':>6s} {'~IoU_f':>8s}")
    for step, value in history:
        print(f"{step:6d} {value:8.2f}")
    dashboard = (f"   dashboard: occprophet mlflow-ui --mlflow-uri {summary['tracking_uri']}"
                 if client is not None else "")
    print(f"\nsummary: {path}\ncurve: {out / 'curve.png'}{dashboard}")
    return 0

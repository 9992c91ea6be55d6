"""``occprophet <verb>``: every verb is a thin wiring of library functions.

Verbs: ``presets``, ``config``, ``profile`` (params / MACs / FLOPs, measured latency and
memory), ``train`` (Ray Train + MLflow), ``evaluate`` (model or baseline, metric JSON),
``data synth|bench|show`` (the synthetic world), ``mlflow-ui`` (the dashboard on loopback),
``demo`` (the quickstart main job).
"""

from __future__ import annotations

import argparse
import json
import sys

import yaml

from .config import ConfigError, list_presets, load_config, preset_description

#: the paper's complexity figures, printed next to ours (params M, MACs G)
PAPER_COMPLEXITY = {
    "paper-nuscenes": (82.0, 1985.0),
    "paper-r18 (linear forecaster = paper E4A row)": (67.0, 1737.0),
    "ocfnet-nuscenes": (370.0, 6434.0),
}


def _add_config_args(p: argparse.ArgumentParser, default: str = "cpu-smoke") -> None:
    p.add_argument("--preset", default=default, help=f"named config ({', '.join(list_presets())})")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set model.forecaster=linear (repeatable)")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def cmd_presets(args: argparse.Namespace) -> int:
    for name in list_presets():
        print(f"{name:18s} {preset_description(name)}")
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    cfg = load_config(args.preset, args.overrides)
    print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    return 0


def cmd_profile(args: argparse.Namespace) -> int:
    from .profiling import measure, profile

    cfg = load_config(args.preset, args.overrides)
    if args.measure and args.part:
        return _cmd_benchmark(args, cfg)
    report = profile(cfg)
    if args.measure:
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        report["measured"] = measure(cfg, device=args.device, iters=args.iters, warmup=args.warmup,
                                     train_step=not args.forward_only, progress=_log)
    if args.json:
        print(json.dumps(report, indent=None if args.compact else 2))
    else:
        print(format_profile(report))
    return 0


def _cmd_benchmark(args: argparse.Namespace, cfg) -> int:
    """``profile --measure --part ...``: subprocess-per-measurement timings, two variants."""
    from .benchmark import format_table, run_benchmark

    if args.compare_ref and args.compare_set:
        raise SystemExit("--compare-ref and --compare-set are exclusive")
    for override in args.compare_set:          # fail here, not in the tenth subprocess
        load_config(args.preset, args.overrides + [override])
    device = args.device or "cpu"
    phases = (["forward"] if args.forward_only else ["train"] if args.train_only
              else ["forward", "train"])
    threads = args.threads or __import__("torch").get_num_threads()
    _log(f"benchmark {cfg.preset} part={args.part} device={device} threads={threads} "
         f"repeat={args.repeat} warmup={args.warmup} (one fresh process per measurement)")
    variants = run_benchmark(args.preset, args.part, args.overrides, device=device,
                             repeat=args.repeat, warmup=args.warmup, threads=threads,
                             phases=phases, compare_ref=args.compare_ref,
                             compare_set=args.compare_set, profile_rows=args.profile_ops,
                             log=_log)
    if not args.profile_ops:
        print(f"{cfg.preset} {args.part} on {device}, {threads} threads, "
              f"{args.repeat} fresh process(es) per phase and variant:")
        print(format_table(variants, phases))
        if args.json:
            print(json.dumps({v.name: v.results for v in variants}))
    return 0


def format_profile(report: dict) -> str:
    lines = [f"{report['preset']}: {report['architecture']} / {report['backbone']} / "
             f"{report['representation']}  params {report['params_m']:.2f} M  "
             f"MACs {report['macs_g']:.1f} G  FLOPs {report['flops_g']:.1f} G",
             f"  {'component':14s} {'params M':>10s} {'MACs G':>10s}"]
    for name, row in report["breakdown"].items():
        lines.append(f"  {name:14s} {row['params_m']:10.3f} {row['macs_g']:10.2f}")
    measured = report.get("measured")
    if measured:
        lines.append(f"  measured on {measured['device']} ({measured['precision']}, "
                     f"batch {measured['batch_size']}):")
        for phase in ("forward", "train_step"):
            if phase in measured:
                r = measured[phase]
                lines.append(f"    {phase:10s} {r['latency_ms']:10.1f} ms  {r['per_second']:.2f}/s  "
                             f"peak {r['peak_memory_mb']:.0f} MB")
    return "\n".join(lines)


#: the wall-clock budget the demo presets' schedules are sized for (cpu-demo: 2 epochs on 2 cores)
DEMO_NOMINAL_MINUTES = 15


def demo_schedule(cfg, minutes: float, workers: int) -> dict[str, int]:
    """``train.max_steps`` / ``train.val_every`` for a ``minutes`` training budget.

    The resolved schedule (``schedule_steps`` at ``train_sequences // workers`` samples per rank)
    is taken to fill ``DEMO_NOMINAL_MINUTES``: ``max_steps = round(total * minutes / nominal)``,
    and ``val_every`` is chosen so the run validates as often as the nominal one does
    (``ceil(total / val_every)`` times, the last at the final step).  Deterministic: nothing is
    timed.
    """
    import math

    from .train.runner import schedule_steps

    if not minutes > 0:
        raise ValueError(f"--minutes must be > 0, got {minutes}")
    _, total, val_every = schedule_steps(cfg.train, cfg.data.train_sequences // max(workers, 1))
    max_steps = max(1, round(total * minutes / DEMO_NOMINAL_MINUTES))
    validations = max(1, math.ceil(total / val_every))
    return {"max_steps": max_steps, "val_every": max(1, math.ceil(max_steps / validations)),
            "validations": validations, "nominal_steps": total, "nominal_val_every": val_every}


def _demo_checkpoint(summary: dict) -> tuple[str, str]:
    """(directory, where it came from) of the run's best weights: the MLflow ``best_checkpoint``
    artifact, else Ray's best checkpoint (tracking degraded)."""
    if summary.get("mlflow_run_id"):
        try:
            path = _download_best_checkpoint(argparse.Namespace(
                run_id=summary["mlflow_run_id"], mlflow_uri=summary["tracking_uri"]))
            return path, f"MLflow run {summary['mlflow_run_id']} artifact best_checkpoint"
        except Exception as err:  # noqa: BLE001 - fall back to Ray's copy, say so
            _log(f"warning: best_checkpoint artifact not downloaded ({type(err).__name__}: {err})")
    if summary.get("best_checkpoint"):
        return summary["best_checkpoint"], "Ray best checkpoint (no MLflow artifact)"
    raise ValueError("the run has no best checkpoint to evaluate (no validation scored)")


def cmd_demo(args: argparse.Namespace) -> int:
    """Profile the paper configurations, train cpu-demo on Ray, compare with the baselines."""
    import os
    import time
    from pathlib import Path

    import torch
    from mlflow import MlflowClient

    from .evaluate import baseline_lines, compare_with_baselines, format_comparison, save_summary
    from .profiling import profile
    from .train.runner import SCORE_METRIC, load_model
    from .train.service import format_summary, run_training
    from .viz import curve_figure, save_figure

    if args.minutes is not None and (args.max_steps is not None or args.epochs is not None):
        raise ValueError("--minutes sets the schedule itself; drop --max-steps / --epochs")
    _log("== complexity of the paper configurations (meta device, no memory used)")
    rows = [("paper-nuscenes", []), ("paper-r18 (linear forecaster = paper E4A row)",
                                      ["model.forecaster=linear"]), ("ocfnet-nuscenes", [])]
    print(f"{'config':48s} {'params M':>9s} {'paper':>6s} {'MACs G':>8s} {'paper':>6s}")
    for label, sets in rows:
        r = profile(load_config(label.split()[0], sets))
        p_params, p_macs = PAPER_COMPLEXITY[label]
        print(f"{label:48s} {r['params_m']:9.1f} {p_params:6.0f} {r['macs_g']:8.0f} {p_macs:6.0f}")

    if args.workers is None:
        args.workers = max(1, min(2, os.cpu_count() or 1))
    overrides = _train_overrides(args)
    cfg = load_config(args.preset, overrides)
    if args.minutes is not None:
        plan = demo_schedule(cfg, args.minutes, args.workers)
        cfg = load_config(args.preset, overrides + [f"train.max_steps={plan['max_steps']}",
                                                    f"train.val_every={plan['val_every']}"])
        print(f"--minutes {args.minutes:g}: train.max_steps={plan['max_steps']} "
              f"train.val_every={plan['val_every']} ({plan['validations']} validation(s); the "
              f"schedule's {plan['nominal_steps']} steps, validating every "
              f"{plan['nominal_val_every']}, are sized for {DEMO_NOMINAL_MINUTES} min)")
    _log(f"== training {cfg.preset} on the {cfg.data.dataset} world with {args.workers} Ray worker(s)")
    summary = run_training(cfg, _run_spec(args))
    print(format_summary(summary))
    if summary.get("error"):
        return 1

    checkpoint, origin = _demo_checkpoint(summary)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model, _, meta = load_model(checkpoint, device)
    n = cfg.data.val_sequences
    _log(f"== the best checkpoint (step {meta.get('step')}, {origin}) and the baselines on the "
         f"same {n} val sequences, one pass")
    started = time.perf_counter()
    result = compare_with_baselines(cfg, model, limit=n, progress=_log, device=device,
                                    prefix=cfg.train.val_limit)
    result.update({"steps": summary.get("steps"), "checkpoint_step": meta.get("step"),
                   "checkpoint": origin, "mlflow_run_id": summary.get("mlflow_run_id"),
                   "minutes": args.minutes, "train_wall_s": summary.get("wall_s"),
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
    if "at_prefix" in result:  # the same weights on the same sequences: should match the curve
        best = summary.get("metrics", {}).get("best/score")
        rescored = result["at_prefix"]["model"]["iou_f_pooled"]
        print("best checkpoint re-scored there: ~IoU_f "
              + ("-" if rescored is None else f"{rescored:.2f}")
              + f" (in training: {'-' if best is None else f'{best:.2f}'})")
    print(f"{'step':>6s} {'~IoU_f':>8s}")
    for step, value in history:
        print(f"{step:6d} {value:8.2f}")
    dashboard = (f"   dashboard: occprophet mlflow-ui --mlflow-uri {summary['tracking_uri']}"
                 if client is not None else "")
    print(f"\nsummary: {path}\ncurve: {out / 'curve.png'}{dashboard}")
    return 0


def _add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=None,
                   help="Ray Train workers (DDP processes); train: 1, demo: up to 2")
    p.add_argument("--cpus-per-worker", type=float, default=1)
    p.add_argument("--gpus-per-worker", type=float, default=0)
    p.add_argument("--mock-gpu", action="store_true",
                   help="request GPUs as the MOCK_GPU resource and train on CPU (CI, scheduling tests)")
    p.add_argument("--placement-strategy", default="PACK",
                   choices=["PACK", "SPREAD", "STRICT_PACK", "STRICT_SPREAD"],
                   help="how the workers spread over nodes (STRICT_SPREAD: one per node)")
    p.add_argument("--storage", default="outputs/ray", help="checkpoint root (shared by all nodes)")
    p.add_argument("--name", default=None, help="run name; same storage + name resumes")
    p.add_argument("--mlflow-uri", default=None, help="tracking URI (default sqlite:///<cwd>/mlflow.db)")
    p.add_argument("--experiment", default="occprophet", help="MLflow experiment")
    p.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS or local)")
    p.add_argument("--max-failures", type=int, default=3, help="worker restarts from checkpoint")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--max-steps", type=int, default=None)
    length.add_argument("--epochs", type=int, default=None)


def _run_spec(args: argparse.Namespace):
    from .train.service import RunSpec

    return RunSpec(name=args.name, workers=args.workers or 1, cpus_per_worker=args.cpus_per_worker,
                   gpus_per_worker=args.gpus_per_worker, mock_gpu=args.mock_gpu,
                   placement_strategy=args.placement_strategy, storage=args.storage,
                   tracking_uri=args.mlflow_uri, experiment=args.experiment, address=args.address,
                   max_failures=args.max_failures)


def _train_overrides(args: argparse.Namespace) -> list[str]:
    extra = list(args.overrides)
    if args.max_steps is not None:
        extra.append(f"train.max_steps={args.max_steps}")
    if args.epochs is not None:
        extra += [f"train.epochs={args.epochs}", "train.max_steps=null"]
    return extra


def cmd_train(args: argparse.Namespace) -> int:
    from .train.service import format_summary, run_training

    cfg = load_config(args.preset, _train_overrides(args))
    summary = run_training(cfg, _run_spec(args))
    print(format_summary(summary))
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    return 1 if summary.get("error") else 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from .sweep import SweepPlan, SweepSettings, load_spec, run_sweep

    plan = SweepPlan(spec=load_spec(args.spec), source=args.spec,
                     preset=args.preset, overrides=_train_overrides(args), only=args.only,
                     seeds=args.seeds, samples=args.samples)
    settings = SweepSettings(
        name=args.name, storage=args.storage, tracking_uri=args.mlflow_uri,
        experiment=args.experiment, address=args.address, max_concurrent=args.max_concurrent,
        resume=args.resume, workers=args.workers, cpus_per_worker=args.cpus_per_worker,
        gpus_per_worker=args.gpus_per_worker, mock_gpu=args.mock_gpu,
        max_failures=args.max_failures)
    plan.check()
    if args.print_plan:
        print(json.dumps(_sweep_plan_rows(plan), indent=2))
        return 0
    if args.profile:
        print(_sweep_complexity(plan))
        return 0
    summary = run_sweep(plan, settings)
    from .sweep import to_markdown
    print(to_markdown(summary["table"]))
    print(f"sweep {summary['name']}: {summary['status']}, {summary['trials']} trial(s) in "
          f"{summary['wall_s']} s; table {summary['files'].get('markdown')}; MLflow parent run "
          f"{summary['parent_run_id']} ({summary['tracking_uri']})")
    for error in summary["errors"]:
        print(f"  trial error: {error}")
    if args.json:
        print(json.dumps({k: v for k, v in summary.items() if k != "table"}, indent=2, default=str))
    return {"FINISHED": 0, "KILLED": 130}.get(summary["status"], 1)


def _sweep_complexity(plan) -> str:
    """Params / MACs of every row at the sweep's preset (meta device), next to the paper's."""
    from .profiling import profile

    lines = [f"{plan.spec.name} at {plan.preset or plan.spec.preset} (counted on the meta device)",
             f"{'variant':24s} {'params M':>9s} {'paper':>6s} {'MACs G':>9s} {'paper':>6s}"]
    for variant in plan.trial_variants:
        report = profile(plan.trial_config(variant.name, plan.trial_seeds[0]))
        paper = {k: f"{variant.paper[k]:.0f}" if k in variant.paper else "-"
                 for k in ("params_m", "macs_g")}
        lines.append(f"{variant.display:24s} {report['params_m']:9.3f} {paper['params_m']:>6s} "
                     f"{report['macs_g']:9.1f} {paper['macs_g']:>6s}")
    return "\n".join(lines)


def _sweep_plan_rows(plan) -> list[dict]:
    """Every grid trial's variant, seed and the config values it changes (--print-plan)."""
    base = plan.trial_config(seed=plan.trial_seeds[0]).to_flat_dict()
    rows = []
    for variant in plan.trial_variants or [None]:
        for seed in plan.trial_seeds:
            flat = plan.trial_config(variant.name if variant else None, seed).to_flat_dict()
            rows.append({"variant": variant.name if variant else "(searched)", "seed": seed,
                         "changes": {k: v for k, v in flat.items() if base.get(k) != v}})
    return rows


def cmd_report(args: argparse.Namespace) -> int:
    from mlflow import MlflowClient

    from .sweep import build_table, publish_table, to_markdown
    from .tracking import resolve_tracking_uri

    uri = resolve_tracking_uri(args.mlflow_uri)
    table = build_table(uri, args.sweep_run)
    out = args.out or f"sweep-report-{table['sweep']}"
    client = MlflowClient(uri) if args.log_mlflow else None
    files = publish_table(table, out, client, args.sweep_run)
    print(to_markdown(table))
    print(f"written: {', '.join(files.values())}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluate import check_source, evaluate
    from .metrics import format_table

    model, device = None, args.device or "cpu"
    if args.baseline is None and not (args.checkpoint or args.run_id):
        raise ValueError("evaluate needs --baseline NAME, --checkpoint PATH or --run-id ID")
    # refuse a baseline that cannot take a model before loading or downloading anything
    check_source(args.baseline, bool(args.checkpoint or args.run_id))
    if args.checkpoint or args.run_id:
        from .train.runner import load_model

        path = args.checkpoint or _download_best_checkpoint(args)
        model, cfg, _meta = load_model(path, device)
        if args.overrides or args.preset_given:
            cfg = cfg.model_validate({**cfg.model_dump(mode="json"),
                                      **_data_only(load_config(args.preset, args.overrides))})
    else:
        cfg = load_config(args.preset, args.overrides)
    result = evaluate(cfg, args.split, baseline=args.baseline, model=model, limit=args.limit,
                      device=device, progress=_log)
    if args.log_mlflow and args.run_id:
        from mlflow import MlflowClient

        from .tracking import resolve_tracking_uri
        client = MlflowClient(resolve_tracking_uri(args.mlflow_uri))
        for key, value in result["metrics"].items():
            if isinstance(value, float) and value == value:  # NaN (empty class) is not logged
                client.log_metric(args.run_id, f"eval/{args.split}/{key}", value)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(format_table(result["metrics"]))
    return 0


def _data_only(cfg) -> dict:
    """The data group of a config: which split/world to score a checkpoint on."""
    return {"data": cfg.data.model_dump(mode="json")}


def _download_best_checkpoint(args: argparse.Namespace) -> str:
    import mlflow

    from .tracking import resolve_tracking_uri

    uri = resolve_tracking_uri(args.mlflow_uri)
    return mlflow.artifacts.download_artifacts(run_id=args.run_id, artifact_path="best_checkpoint",
                                               tracking_uri=uri)


def cmd_mlflow_ui(args: argparse.Namespace) -> int:
    import subprocess

    from .tracking import mlflow_ui_command, resolve_tracking_uri

    command = mlflow_ui_command(resolve_tracking_uri(args.mlflow_uri), host=args.host, port=args.port)
    _log("$ " + " ".join(command))
    if args.print_only:
        print(" ".join(command))
        return 0
    return subprocess.call(command)


def cmd_mlflow_server(args: argparse.Namespace) -> int:
    import os

    from .mlflow_server import BACKEND_ENV, run_server

    # the server replaces this process (exec) unless --print-only; the password is never shown
    command = run_server(args.backend_store_uri or os.environ.get(BACKEND_ENV, ""),
                         args.artifacts_destination, host=args.host, port=args.port,
                         workers=args.workers, print_only=args.print_only, log=_log)
    print(command)
    return 0


def cmd_data(args: argparse.Namespace) -> int:
    cfg = load_config(args.preset, args.overrides)
    if args.data_verb == "bench":
        from .data.synthetic import bench
        report = bench(cfg, n=args.sequences)
        print(json.dumps(report) if args.json else
              "\n".join(f"{k:28s} {v}" for k, v in report.items()))
    elif args.data_verb == "synth":
        from .data.export import export_synthetic
        out = export_synthetic(cfg, args.out, sequences=args.sequences, split=args.split)
        print(json.dumps(out, indent=2, default=str) if isinstance(out, dict) else out)
    elif args.data_verb == "show":
        from .data.synthetic import SyntheticDataset, show
        dataset = SyntheticDataset(cfg, split=args.split, debug=True)
        for index in args.index:
            written = show(dataset[index], cfg, f"{args.out}/{args.split}-{index:05d}")
            _log(f"sequence {index}: {written}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="occprophet", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="verb", required=True)

    p = sub.add_parser("presets", help="list the named configurations")
    p.set_defaults(fn=cmd_presets)

    p = sub.add_parser("config", help="print a resolved configuration as YAML")
    _add_config_args(p)
    p.set_defaults(fn=cmd_config)

    p = sub.add_parser("profile", help="params, MACs/FLOPs per component; --measure for latency")
    _add_config_args(p, default="paper-nuscenes")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--compact", action="store_true", help="with --json: one line")
    p.add_argument("--measure", action="store_true",
                   help="also measure latency / peak memory on the current device")
    p.add_argument("--device", default=None, help="device for --measure (default: cuda if present)")
    p.add_argument("--iters", type=int, default=3, help="timed iterations for --measure")
    p.add_argument("--warmup", type=int, default=1, help="untimed iterations for --measure")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads for --measure")
    p.add_argument("--forward-only", action="store_true", help="skip the train-step measurement")
    p.add_argument("--part", choices=("voxel-branch", "model"), default=None,
                   help="with --measure: benchmark this part, one fresh process per measurement "
                        "(peak RSS honest on CPU), min / median over --repeat")
    p.add_argument("--repeat", type=int, default=3, help="with --part: measurements per phase")
    p.add_argument("--train-only", action="store_true", help="with --part: skip the forward")
    p.add_argument("--compare-ref", metavar="GITREF", default=None,
                   help="with --part: also measure the code at GITREF (temp git worktree), "
                        "interleaved")
    p.add_argument("--compare-set", metavar="KEY=VALUE", action="append", default=[],
                   help="with --part: also measure with these extra overrides, interleaved")
    p.add_argument("--profile-ops", type=int, default=0, metavar="ROWS",
                   help="with --part: instead of timing, print torch.profiler's top ROWS ops")
    p.set_defaults(fn=cmd_profile)

    p = sub.add_parser("train", help="train on Ray Train (DDP), tracked in MLflow")
    _add_config_args(p, default="cpu-demo")
    _add_run_args(p)
    p.add_argument("--json", action="store_true", help="also print the summary as JSON")
    p.set_defaults(fn=cmd_train)

    p = sub.add_parser("sweep", help="a Ray Tune sweep of a tune_spaces/*.yaml table, in MLflow")
    p.add_argument("spec", help="sweep spec, e.g. tune_spaces/components.yaml")
    p.add_argument("--preset", default=None, help="replace the spec's preset (e.g. cpu-demo; the "
                   "preset then keeps its own schedule)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value in every trial (repeatable)")
    _add_run_args(p)
    p.set_defaults(storage="outputs/sweeps", cpus_per_worker=None, gpus_per_worker=None)  # None: the spec's
    p.add_argument("--max-concurrent", type=int, default=None,
                   help="trials at once (default: as many as the cluster's resources hold)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted sweep (finished trials are not re-run)")
    p.add_argument("--only", nargs="+", default=[], metavar="VARIANT", help="run these rows only")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="replace the spec's seeds")
    p.add_argument("--samples", type=int, default=None, help="searched sweeps: replace num_samples")
    p.add_argument("--print-plan", action="store_true", help="print the trials, run nothing")
    p.add_argument("--profile", action="store_true",
                   help="print every row's params / MACs (paper size in seconds), run nothing")
    p.add_argument("--json", action="store_true", help="also print the summary as JSON")
    p.set_defaults(fn=cmd_sweep)

    p = sub.add_parser("report", help="rebuild a sweep's table (markdown, CSV, plot) from MLflow")
    p.add_argument("--sweep-run", required=True, help="the sweep's MLflow parent run id")
    p.add_argument("--mlflow-uri", default=None)
    p.add_argument("--out", default=None, help="directory (default ./sweep-report-<sweep>)")
    p.add_argument("--log-mlflow", action="store_true", help="also log the table to the parent run")
    p.set_defaults(fn=cmd_report)

    p = sub.add_parser("evaluate", help="metric JSON of a checkpoint, an MLflow run or a baseline")
    _add_config_args(p, default="cpu-demo")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--checkpoint", help="checkpoint directory (full or weights-only)")
    source.add_argument("--run-id", help="MLflow run id: evaluates its best_checkpoint artifact")
    p.add_argument("--baseline", default=None, help="all-free, static-world, oracle-static-world, "
                   "constant-velocity; static-world alone copies the ground-truth present, with "
                   "--checkpoint / --run-id the model's own present (no other baseline takes a model)")
    p.add_argument("--split", default="val", choices=["train", "val"])
    p.add_argument("--limit", type=int, default=None, help="first N sequences only")
    p.add_argument("--device", default=None)
    p.add_argument("--mlflow-uri", default=None)
    p.add_argument("--log-mlflow", action="store_true", help="with --run-id: log the metrics to it")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_evaluate)

    p = sub.add_parser("data", help="the synthetic world: synth (write Cam4DOcc layout), bench, show")
    data_sub = p.add_subparsers(dest="data_verb", required=True)
    for verb, text in (("synth", "write N sequences in the Cam4DOcc on-disk layout"),
                       ("bench", "sequences per second per worker"),
                       ("show", "pictures of sequences (cameras, labels over 7 frames, flow)")):
        q = data_sub.add_parser(verb, help=text)
        _add_config_args(q, default="cpu-demo")
        q.add_argument("--split", default="train", choices=["train", "val"])
        if verb in ("synth", "show"):
            q.add_argument("--out", required=True, help="output directory")
        if verb == "show":
            q.add_argument("--index", type=int, nargs="+", default=[0])
        else:
            q.add_argument("--sequences", type=int, default=20)
        q.add_argument("--json", action="store_true")
        q.set_defaults(fn=cmd_data)

    p = sub.add_parser("mlflow-ui", help="open the MLflow dashboard on loopback")
    p.add_argument("--mlflow-uri", default=None)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=5000)
    p.add_argument("--print-only", action="store_true", help="print the command, do not run it")
    p.set_defaults(fn=cmd_mlflow_ui)

    p = sub.add_parser("mlflow-server", help="team MLflow server: database backend store, "
                       "artifacts served through it")
    p.add_argument("--backend-store-uri", default=None,
                   help="SQLAlchemy URI, e.g. postgresql://USER:PASSWORD@HOST:5432/DB "
                   "(default: $MLFLOW_BACKEND_STORE_URI)")
    p.add_argument("--artifacts-destination", default="./mlartifacts",
                   help="artifact store the server proxies: a directory or s3://bucket/prefix")
    p.add_argument("--host", default="127.0.0.1", help="bind address (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=5000)
    p.add_argument("--workers", type=int, default=None, help="server processes (MLflow default: 4)")
    p.add_argument("--print-only", action="store_true",
                   help="print the command (password hidden); check and start nothing")
    p.set_defaults(fn=cmd_mlflow_server)

    p = sub.add_parser("demo", help="quickstart main job: profile, train cpu-demo, compare baselines")
    _add_config_args(p, default="cpu-demo")
    _add_run_args(p)
    p.add_argument("--minutes", type=float, default=None,
                   help=f"training budget: scales the preset's steps and validation interval "
                   f"(sized for {DEMO_NOMINAL_MINUTES} min) by MINUTES/{DEMO_NOMINAL_MINUTES}")
    p.set_defaults(fn=cmd_demo, workers=None)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    args.preset_given = "--preset" in argv
    try:
        return args.fn(args)
    except KeyboardInterrupt:
        print("occprophet: interrupted", file=sys.stderr)
        return 130
    except ConfigError as err:
        print(f"occprophet: {err}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as err:
        print(f"occprophet: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:  # CheckpointError, TrackingError: say what, not a traceback
        from .tracking import TrackingError
        from .train.runner import CheckpointError
        if isinstance(err, (CheckpointError, TrackingError)):
            print(f"occprophet: error: {err}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())

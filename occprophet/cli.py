"""``occprophet <verb>``: every verb is a thin wiring of library functions.

Verbs: ``presets`` (list named configs), ``config`` (print a resolved config), ``profile``
(params / MACs / FLOPs, optionally measured latency and memory), ``demo`` (the quickstart main
job: profile the paper configs, then train a few steps on the embedded synthetic world).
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


def cmd_demo(args: argparse.Namespace) -> int:
    from .profiling import profile
    from .train.smoke import smoke_train

    _log("== complexity of the paper configurations (meta device, no memory used)")
    rows = [("paper-nuscenes", []), ("paper-r18 (linear forecaster = paper E4A row)",
                                      ["model.forecaster=linear"]), ("ocfnet-nuscenes", [])]
    print(f"{'config':48s} {'params M':>9s} {'paper':>6s} {'MACs G':>8s} {'paper':>6s}")
    for label, sets in rows:
        r = profile(load_config(label.split()[0], sets))
        p_params, p_macs = PAPER_COMPLEXITY[label]
        print(f"{label:48s} {r['params_m']:9.1f} {p_params:6.0f} {r['macs_g']:8.0f} {p_macs:6.0f}")
    _log(f"== {args.steps} training steps of {args.preset} on the synthetic world")
    summary = smoke_train(load_config(args.preset, args.overrides), steps=args.steps, progress=_log)
    print(json.dumps(summary, indent=2))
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
    p.set_defaults(fn=cmd_profile)

    p = sub.add_parser("demo", help="quickstart main job: profile + a short synthetic training")
    _add_config_args(p, default="cpu-demo")
    p.add_argument("--steps", type=int, default=20)
    p.set_defaults(fn=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except ConfigError as err:
        print(f"occprophet: {err}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as err:
        print(f"occprophet: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""The ``occprophet data`` verbs: prepare (raw nuScenes / Lyft on Ray), synth, bench, show."""

from __future__ import annotations

import argparse
import json

from .cli_help import add_config_args, add_verb, log
from .config import load_config


def cmd_data(args: argparse.Namespace) -> int:
    """Run the data verb in ``args.data_verb``; exit 1 when a prepared scene failed."""
    cfg = load_config(args.preset, args.overrides)
    if args.data_verb == "bench":
        from .data.bench import bench
        report = bench(cfg, n=args.sequences, split=args.split)
        print(json.dumps(report) if args.json else
              "\n".join(f"{k:28s} {v}" for k, v in report.items()))
    elif args.data_verb == "synth":
        from .data.export import export_synthetic
        out = export_synthetic(cfg, args.out, sequences=args.sequences, split=args.split,
                               jpeg_quality=args.jpeg_quality, jpeg_chroma=args.jpeg_chroma,
                               label_formats=tuple(args.labels), write_instance="ragged" in args.labels)
        print(json.dumps(out, indent=2, default=str) if isinstance(out, dict) else out)
    elif args.data_verb == "prepare":
        from .data.prepare import PrepareOptions, prepare
        options = PrepareOptions(root=args.root, out=args.out, version=args.version, dataset=args.dataset,
                                 classes=args.classes, depth=args.depth, ragged=args.ragged,
                                 address=args.address, workers=args.workers, splits_file=args.splits,
                                 pace_s=args.pace_s)
        manifest = prepare(cfg, options, log=log)
        if args.json:
            print(json.dumps(manifest, sort_keys=True))
        failed = sum(c["failed_scenes"] for c in manifest["splits"].values())
        return 1 if failed else 0
    elif args.data_verb == "show":
        from .data.synthetic import SyntheticDataset, show
        dataset = SyntheticDataset(cfg, split=args.split, debug=True)
        for index in args.index:
            written = show(dataset[index], cfg, f"{args.out}/{args.split}-{index:05d}")
            log(f"sequence {index}: {written}")
    return 0


def add_data_verb(sub) -> None:
    """``occprophet data <prepare|synth|bench|show>``."""
    p = add_verb(sub, "data", "prepare (raw nuScenes / Lyft -> Cam4DOcc data, on Ray); the synthetic "
                 "world: synth (write the Cam4DOcc layout), bench, show")
    data_sub = p.add_subparsers(dest="data_verb", required=True)
    q = add_verb(data_sub, "prepare", "raw nuScenes / Lyft -> Cam4DOcc info pickles, labels (compact, "
                 "--ragged) and --depth targets, one Ray task per scene; restartable")
    add_config_args(q, default="paper-nuscenes")  # the label grid and frame counts
    q.add_argument("--root", required=True, help="raw dataset root (holds <version>/*.json, samples/ ...)")
    q.add_argument("--out", default=None, help="output directory, local or shared (default: --root)")
    q.add_argument("--version", default=None, help="table folder: v1.0-trainval (default), v1.0-mini, "
                   "v1.0-test, ...; lyft: train_data (default)")
    q.add_argument("--dataset", default="nuscenes", choices=["nuscenes", "lyft"],
                   help="raw layout: nuScenes tables, or Lyft's nuScenes-shaped train_data/")
    q.add_argument("--classes", default="gmo", choices=["gmo", "mmo"],
                   help="gmo: one movable class (Cam4DOcc V1.1); mmo: 8 classes (V1.2)")
    q.add_argument("--depth", action="store_true", help="also per-camera sparse LiDAR depth targets")
    q.add_argument("--ragged", action="store_true", help="also upstream's ragged segmentation/instance/flow files")
    q.add_argument("--address", default=None, help="Ray cluster address (default: an embedded local Ray)")
    q.add_argument("--workers", type=int, default=None, help="scene tasks in flight (default: all cluster CPUs)")
    q.add_argument("--splits", default=None, metavar="FILE",
                   help='JSON {"train": [scene names], "val": [...]} for versions without a built-in split')
    q.add_argument("--pace-s", type=float, default=0.0, help=argparse.SUPPRESS)  # restart tests: sleep per window
    q.add_argument("--json", action="store_true", help="print the manifest as one JSON line")
    q.set_defaults(fn=cmd_data)
    for verb, text in (("synth", "write N sequences in the Cam4DOcc on-disk layout"),
                       ("bench", "sequences per second per worker (of the cache at data.root when set)"),
                       ("show", "pictures of sequences (cameras, labels over 7 frames, flow)")):
        q = add_verb(data_sub, verb, text)
        add_config_args(q, default="cpu-demo")
        q.add_argument("--split", default="train", choices=["train", "val"], help="which split")
        if verb in ("synth", "show"):
            q.add_argument("--out", required=True, help="output directory")
        if verb == "show":
            q.add_argument("--index", type=int, nargs="+", default=[0], help="sequence indices to draw")
        else:
            q.add_argument("--sequences", type=int, default=20, help="sequences to write / time")
        if verb == "synth":
            q.add_argument("--jpeg-quality", type=int, default=98, help="JPEG quality")
            q.add_argument("--jpeg-chroma", choices=["444", "420"], default="444",
                           help="chroma subsampling; 420 (with --jpeg-quality 95) decodes ~2x faster: "
                                "a training cache")
            q.add_argument("--labels", nargs="+", choices=["ragged", "compact"], default=["ragged", "compact"],
                           help="label files: Cam4DOcc's ragged npz (6.5 MB a paper-size window) and/or "
                                "our compact one (12 kB; all a training cache needs)")
        q.add_argument("--json", action="store_true", help="print the result as JSON")
        q.set_defaults(fn=cmd_data)

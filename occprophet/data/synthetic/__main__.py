"""``python -m occprophet.data.synthetic [--preset P] [-n N] [--show DIR] [--index I] [--set k=v]``

Prints the generation speed of one single-threaded worker (sequences/s and a per-stage
breakdown) and optionally writes the pictures of one sample to DIR.
"""

from __future__ import annotations

import argparse
import json

import torch

from ...config import load_config
from .dataset import SyntheticDataset, bench
from .pictures import show


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m occprophet.data.synthetic", description=__doc__)
    ap.add_argument("--preset", default="cpu-demo")
    ap.add_argument("-n", type=int, default=20, help="sequences to time (0: no timing)")
    ap.add_argument("--show", metavar="DIR", help="write the pictures of one sample here")
    ap.add_argument("--index", type=int, default=0, help="sequence shown with --show")
    ap.add_argument("--split", default="train", choices=("train", "val"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    overrides = list(args.set)
    cfg = load_config(args.preset, overrides)
    if cfg.data.dataset != "synthetic":
        cfg = load_config(args.preset, overrides + ["data.dataset=synthetic"])
    torch.set_num_threads(1)
    if args.n > 0:
        print(json.dumps(bench(cfg, args.n, args.split), indent=1))
    if args.show:
        sample = SyntheticDataset(cfg, args.split, debug=True)[args.index]
        for path in show(sample, cfg, args.show):
            print(path)


if __name__ == "__main__":
    main()

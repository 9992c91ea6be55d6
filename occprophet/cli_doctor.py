"""``occprophet doctor``: its flags and its wiring (the checks: :mod:`occprophet.doctor`)."""

from __future__ import annotations

import argparse
import json

from .cli_help import add_verb, log


def cmd_doctor(args: argparse.Namespace) -> int:
    from .doctor import DoctorOptions, format_rows, rows_as_json, run_doctor

    rows, ok = run_doctor(DoctorOptions(quick=args.quick, address=args.address,
                                        mlflow_uri=args.mlflow_uri, storage=args.storage,
                                        overrides=args.overrides, paper_preset=args.paper_preset,
                                        progress=log))
    print(format_rows(rows))
    if args.json:
        print(json.dumps(rows_as_json(rows), indent=1))
    return 0 if ok else 1


def add_doctor_verb(sub) -> None:
    p = add_verb(sub, "doctor", "check this node or cluster before a long job: environment, Ray, "
                 "MLflow, a short Ray Train run with resume and evaluate, the paper model's "
                 "speed, the data path; one pass/fail table, exit 1 on a failure")
    p.add_argument("--quick", action="store_true", help="skip the paper model (CI: ~2 min on 2 cores)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS or "
                   "an embedded local Ray)")
    p.add_argument("--mlflow-uri", default=None, help="MLflow store to check and record the "
                   "doctor's runs in (experiment occprophet-doctor; default: $MLFLOW_TRACKING_URI, "
                   "else a throwaway store)")
    p.add_argument("--storage", default=None, help="checkpoint root of the doctor's runs: a "
                   "multi-node cluster needs shared storage (default: a throwaway local directory)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value of the training check's cpu-smoke config, e.g. "
                   "--set train.precision=bf16 (repeatable)")
    p.add_argument("--paper-preset", default="paper-nuscenes", help="the paper model measured")
    p.add_argument("--json", action="store_true", help="also print the rows as JSON")
    p.set_defaults(fn=cmd_doctor)

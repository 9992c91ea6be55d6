"""The run flags of ``train``, ``sweep`` and ``demo``, generated from :class:`RunSpec`'s fields.

Each flag's type, choices, help and shown default come from its field; a flag the user does not
give stays out of the namespace (``argparse.SUPPRESS``), so the field's default applies where
it is stated, in ``train/run_spec.py`` (or, for a sweep, the spec's resources first).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from types import NoneType, UnionType
from typing import Any, Literal, Union, get_args, get_origin

from .train.run_spec import WORKER_FIELDS, RunSpec

#: the RunSpec fields that are flags, in --help order (the program sets the others)
RUN_FLAGS = ("workers", "cpus_per_worker", "gpus_per_worker", "mock_gpu", "placement_strategy",
             "storage", "name", "tracking_uri", "experiment", "address", "max_failures", "verbose")
#: flags not spelled as their field: --mlflow-uri, as in every other verb
FLAG_NAMES = {"tracking_uri": "--mlflow-uri"}


def _flag(field: str) -> str:
    return FLAG_NAMES.get(field, "--" + field.replace("_", "-"))


def _argument(annotation: Any, metavar: str) -> dict[str, Any]:
    """argparse keywords of a field type: bool -> a switch, Literal -> choices, X | None -> X."""
    if annotation is bool:
        return {"action": "store_true"}
    if get_origin(annotation) in (Union, UnionType):
        (annotation,) = (a for a in get_args(annotation) if a is not NoneType)
    if get_origin(annotation) is Literal:
        return {"choices": get_args(annotation)}
    return {"type": annotation, "metavar": metavar}


def add_run_flags(p: argparse.ArgumentParser, fields: Mapping[str, Any] | None = None,
                  shown_defaults: Mapping[str, str] | None = None) -> None:
    """One flag per ``RUN_FLAGS`` field; ``fields`` replaces a field's description and default
    (a sweep's own ``name`` / ``storage``), ``shown_defaults`` what --help says its default is."""
    for name in RUN_FLAGS:
        info = (fields or {}).get(name) or RunSpec.model_fields[name]
        default = (shown_defaults or {}).get(name, info.default)
        described = info.description
        if default is not None and default is not False and "(default" not in described:
            described += f" (default: {default})"
        p.add_argument(_flag(name), dest=name, default=argparse.SUPPRESS, help=described,
                       **_argument(RunSpec.model_fields[name].annotation,
                                   _flag(name)[2:].upper().replace("-", "_")))


def given_run_fields(args: argparse.Namespace) -> dict[str, Any]:
    """The RunSpec fields the command line gave."""
    return {name: getattr(args, name) for name in RUN_FLAGS if hasattr(args, name)}


def run_spec(args: argparse.Namespace) -> RunSpec:
    """The RunSpec of a ``train`` / ``demo`` command line: the given flags, defaults elsewhere;
    ValueError in one line naming the flag for a value it refuses."""
    from pydantic import ValidationError

    try:
        return RunSpec(**given_run_fields(args))
    except ValidationError as err:
        problems = []
        for item in err.errors():
            where = ", ".join(_flag(str(part)) for part in item["loc"])
            message = item["msg"].removeprefix("Value error, ")
            problems.append(f"{where}: {message}" if where else message)
        raise ValueError("; ".join(problems)) from None


def add_sweep_run_flags(p: argparse.ArgumentParser) -> None:
    """The run flags of ``sweep``: ``--name`` and ``--storage`` are the sweep's own, and the
    resource flags override the spec's ``resources``."""
    from .sweep.run import SweepSettings

    spec_first = {name: f"the spec's resources, else {RunSpec.model_fields[name].default}"
                  for name in WORKER_FIELDS}
    add_run_flags(p, fields={k: SweepSettings.model_fields[k] for k in ("name", "storage")},
                  shown_defaults=spec_first)


def sweep_settings(args: argparse.Namespace, **fields: Any):
    """The SweepSettings of a ``sweep`` command line (``fields``: its sweep-only flags)."""
    from .sweep.run import SweepSettings

    given = given_run_fields(args)
    own = {k: given.pop(k) for k in ("name", "storage") if k in given}
    return SweepSettings(**own, **fields, run=given)

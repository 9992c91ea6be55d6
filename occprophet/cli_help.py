"""What ``occprophet --help`` says: the product, first steps, and every flag with its default."""

from __future__ import annotations

import argparse
import sys

from .config import list_presets
from .train.run_spec import RunSpec

PRODUCT = """OccProphet: camera-only 4D occupancy forecasting (the OccProphet paper, in plain PyTorch).
Train it distributed on Ray Train, sweep it on Ray Tune, track every run in MLflow, and compare
it with the static-world baselines, on CPUs or GPUs."""
EPILOG = """first steps:
  occprophet demo                     profile, train cpu-demo (a 15-min budget on 2 CPU cores), compare
  occprophet presets                  the named configurations
  occprophet config --preset cpu-demo what `train` runs by default, as YAML
  occprophet train --help             every flag of a verb, with its default
  occprophet mlflow-ui                the dashboard of the runs (sqlite:///./mlflow.db)

The default preset: config cpu-smoke, profile paper-nuscenes, train / evaluate / data / demo
cpu-demo (each verb's --help shows it)."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the epilog's lines; appends ``(default: X)`` to every flag that has a default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "%(default)" in text or "(default" in text or not action.option_strings or \
                default is None or default is False or default == [] or default == argparse.SUPPRESS:
            return text
        return f"{text} (default: %(default)s)"


class VerbParser(argparse.ArgumentParser):
    """Every verb's parser: its defaults shown; an unknown flag is reported with its usage."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def add_verb(sub, name: str, text: str, **kwargs) -> argparse.ArgumentParser:
    """A verb: ``text`` in the verb list and atop its own --help; errors show its own usage."""
    p = sub.add_parser(name, help=text, description=text, **kwargs)
    p.set_defaults(verb_parser=p)
    return p


class _StoreGiven(argparse.Action):
    """Store the value and note that it was given (``args.preset_given``), however it was
    spelled: ``--preset X``, ``--preset=X`` or an abbreviation argparse accepts."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        setattr(namespace, self.dest, values)
        setattr(namespace, f"{self.dest}_given", True)


def add_config_args(p: argparse.ArgumentParser, default: str = "cpu-smoke") -> None:
    """``--preset`` (default ``default``) and repeatable ``--set KEY=VALUE``."""
    p.add_argument("--preset", default=default, action=_StoreGiven,
                   help=f"named config ({', '.join(list_presets())})")
    p.set_defaults(preset_given=False)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set model.forecaster=linear (repeatable)")


def log(msg: str) -> None:
    """A progress line on stderr (stdout carries results: YAML, JSON, tables)."""
    print(msg, file=sys.stderr, flush=True)


#: every verb's --mlflow-uri says what the run flag says
MLFLOW_URI_HELP = RunSpec.model_fields["tracking_uri"].description

"""Ray Tune sweeps that reproduce the paper's ablation tables, one MLflow child run per trial.

``load_spec`` reads a ``tune_spaces/*.yaml`` file, :class:`SweepPlan` adds the command line's
changes, :func:`run_sweep` runs it and :func:`build_table` rebuilds its table from MLflow.
"""

from .report import build_table, publish_table, to_csv, to_markdown
from .run import SweepSettings, run_sweep
from .spec import SweepPlan, SweepSpec, SweepSpecError, load_spec

__all__ = ["load_spec", "SweepSpec", "SweepPlan", "SweepSpecError", "SweepSettings", "run_sweep",
           "build_table", "publish_table", "to_markdown", "to_csv"]

"""MLflow tracking: one run per training job, child runs per sweep trial, fail-fast store checks.

Plain ``mlflow`` client calls (no Ray MLflow integration; Train V2 has none).  Rank 0 of a
training run owns a :class:`RunTracker`; the driver calls :func:`check_tracking` before it
starts any worker.  One module per job:

* :mod:`.uri`: the tracking URI (explicit > ``$MLFLOW_TRACKING_URI`` > ``sqlite:///<cwd>/mlflow.db``)
  and the fail-fast checks of the store;
* :mod:`.tags`: the tags every run carries (preset, variant, git, host, Ray job);
* :mod:`.runs`: finding, opening and registering runs, experiments and their artifact location
  (a sqlite store keeps artifacts next to the database, ``<db dir>/mlartifacts/<experiment>``);
* :mod:`.params`: what params and metrics are made of, written in MLflow-sized batches;
* :mod:`.run_tracker`: :class:`RunTracker` (resume by run name, degraded mode);
* :mod:`.ui`: the dashboard (``occprophet mlflow-ui``).
"""

from .errors import ConfigMismatchError, TrackingError, first_line
from .run_tracker import TERMINAL_STATUSES, RunTracker
from .runs import (DEFAULT_EXPERIMENT, download_artifact_dir, find_runs, latest_run_by_name,
                   log_evaluation)
from .tags import PARENT_TAG, RUN_NAME_TAG, STARTS_TAG, default_tags, ray_tags, variant_of
from .ui import (check_port_free, existing_experiment_id, mlflow_ui_command, mlflow_ui_url,
                 open_dashboard, serve_ui)
from .uri import DB_NAME, check_tracking, resolve_tracking_uri, sqlite_path

__all__ = [
    "TrackingError", "ConfigMismatchError", "RunTracker", "resolve_tracking_uri",
    "check_tracking", "find_runs", "latest_run_by_name", "mlflow_ui_command", "variant_of",
    "default_tags", "sqlite_path", "mlflow_ui_url", "existing_experiment_id", "check_port_free",
    "serve_ui", "first_line", "ray_tags", "DEFAULT_EXPERIMENT", "DB_NAME", "PARENT_TAG",
    "RUN_NAME_TAG", "STARTS_TAG", "TERMINAL_STATUSES", "download_artifact_dir", "log_evaluation",
    "open_dashboard",
]

"""The tags every run carries: preset, variant, git state, host, and the Ray job it ran in."""

from __future__ import annotations

import functools
import json
import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

RUN_NAME_TAG = "occprophet.run_name"
STARTS_TAG = "occprophet.starts"
PARENT_TAG = "mlflow.parentRunId"


def variant_of(cfg: Any) -> str:
    """Short variant string, e.g. ``occprophet/e4a/obs+fc=conditional+ref/r18/ds3``; a model fed
    ground-truth occupancy says so where the backbone would be (``.../occupancy-in/ds3``), and
    the released code's warp adds ``/warp=released``."""
    m = cfg.model
    seen = m.backbone if m.input == "cameras" else "occupancy-in"
    warp = "/warp=released" if m.warp_mode == "released" else ""
    if m.architecture == "ocfnet":
        return f"ocfnet/{seen}{warp}"
    parts = (["obs"] if m.observer else []) + [f"fc={m.forecaster}"] + (["ref"] if m.refiner else [])
    return f"{m.architecture}/{m.representation}/{'+'.join(parts)}/{seen}/ds{m.downsample_layers}{warp}"


@functools.lru_cache(maxsize=1)
def git_state() -> tuple[str | None, bool | None]:
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None, None
    try:
        dirty = bool(subprocess.run(["git", "-C", str(here), "status", "--porcelain", "-uno"],
                                    capture_output=True, text=True, timeout=5, check=True).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        dirty = None
    return commit or None, dirty


def ray_tags() -> dict[str, str]:
    """``ray_job_id`` and ``ray_submission_id`` of the Ray job this process belongs to, if any.

    The job id: ``$RAY_JOB_ID``, else the runtime context of an initialised Ray (never imports
    or starts Ray just for a tag).  The submission id (``ray job submit``): ``$RAY_JOB_SUBMISSION_ID``,
    else the job config's metadata, which only the driver sees.
    """
    tags: dict[str, str] = {}
    job_id = os.environ.get("RAY_JOB_ID")
    ray = sys.modules.get("ray")
    try:
        if not job_id and ray is not None and ray.is_initialized():
            job_id = ray.get_runtime_context().get_job_id()
    except Exception:  # noqa: BLE001
        job_id = None
    if job_id:
        tags["ray_job_id"] = job_id
    submission = os.environ.get("RAY_JOB_SUBMISSION_ID")
    if not submission:
        try:
            config = json.loads(os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR", "{}"))
            submission = config.get("metadata", {}).get("job_submission_id")
        except (ValueError, AttributeError):
            submission = None
    if submission:
        tags["ray_submission_id"] = submission
    return tags


def default_tags(cfg: Any | None = None) -> dict[str, str]:
    """preset, variant, architecture, git commit (+dirty), Ray job / submission id, host."""
    tags: dict[str, str] = {"host": socket.gethostname()}
    if cfg is not None:
        tags["preset"] = str(cfg.preset)
        tags["variant"] = variant_of(cfg)
        tags["architecture"] = str(cfg.model.architecture)
        tags["input"] = str(cfg.model.input)  # "occupancy": never mistaken for a camera run
    commit, dirty = git_state()
    if commit:
        tags["git_commit"] = commit
        tags["mlflow.source.git.commit"] = commit  # shown by the MLflow UI
        if dirty is not None:
            tags["git_dirty"] = str(dirty).lower()
    tags.update(ray_tags())
    return tags

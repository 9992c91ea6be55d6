"""The Ray this process runs on: joining a cluster or starting an embedded one, and the
environment every Ray process of ours gets.

Each default below is a workaround for how Ray behaves out of the box on a small or shared
machine; the comment at each says which.  Users can override any of them in the environment.
"""

from __future__ import annotations

import os
from typing import Any

from .resources import MOCK_GPU

#: quiet, deterministic Ray defaults for our processes (users can override in the environment)
RAY_ENV_DEFAULTS = {"RAY_TRAIN_ENABLE_V2_MIGRATION_WARNINGS": "0", "RAY_USAGE_STATS_ENABLED": "0",
                    "RAY_TRAIN_ENABLE_PRINT_PATCH": "0",  # progress lines once, not twice
                    # Ray Train gives a worker group 60 s to start (new processes importing torch
                    # and Ray Train), then kills it and starts over: on a busy 2-core node one
                    # attempt can take longer than that, and every retry would die the same way
                    "RAY_TRAIN_WORKER_GROUP_START_TIMEOUT_S": "600"}

#: Ray starts one idle worker per CPU for the first driver, and more ahead of queued work: each
#: a Python process importing Ray, then ~1 CPU-s a minute while it idles, that may never run
#: anything (a run's actors, controller and workers, start processes of their own); on a
#: laptop, one per core.  Measured on a 2-core node: a one-worker run 2.2-2.6 CPU-s cheaper
#: without them, and not slower.
NO_IDLE_WORKERS = {"RAY_prestart_worker_first_driver": "0", "RAY_enable_worker_prestart": "0"}

#: and for a single-node Ray this process starts: no node of it is ever drained, so Ray Train's
#: preemption watcher (one more actor per run, polling for node drains) has nothing to watch.
#: Ray starts its workers at nice 15, right beside a dedicated node's raylet but starved on a
#: shared machine: with two busy processes beside it, a sweep's second trial waited 10+ min for
#: its worker actors (each getting ~4 % of a core) to finish importing.  On our own single-node
#: Ray the workers run at the priority of the command that started them.  And no warm idle
#: workers (``NO_IDLE_WORKERS``).
EMBEDDED_RAY_ENV_DEFAULTS = {**RAY_ENV_DEFAULTS, "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0",
                             "RAY_worker_niceness": "0", **NO_IDLE_WORKERS}


def init_ray(address: str | None, num_cpus: int | None = None, mock_gpus: int = 0) -> None:
    """Join ``address`` (or ``RAY_ADDRESS``), else start an embedded single-node Ray.

    ``mock_gpus``: an embedded Ray advertises that many ``MOCK_GPU`` resources (see ``MOCK_GPU``).
    """
    import ray

    for key, value in RAY_ENV_DEFAULTS.items():
        os.environ.setdefault(key, value)
    if ray.is_initialized():
        return
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, log_to_driver=True)
    else:
        start_local_ray(num_cpus or os.cpu_count() or 1,
                        resources={MOCK_GPU: mock_gpus} if mock_gpus else None)


def start_local_ray(num_cpus: int, resources: dict[str, float] | None = None,
                    object_store_mb: int = 512, log_to_driver: bool = True) -> str:
    """A new embedded single-node Ray (never a stale ``ray start`` one); returns its GCS address.

    Ray Train's placement-group cleaner (which frees the workers of a trial Tune stopped) finds
    its cluster through the state API, whose address defaults to ``/tmp/ray/ray_current_cluster``
    (the last ``ray start``, possibly another or a dead cluster).  Fixing the dashboard port and
    exporting it as ``RAY_API_SERVER_ADDRESS`` before the start gives every Ray process of this
    cluster the right one.
    """
    import socket

    import ray

    for key, value in EMBEDDED_RAY_ENV_DEFAULTS.items():  # every process of the cluster inherits them
        os.environ.setdefault(key, value)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    os.environ["RAY_API_SERVER_ADDRESS"] = f"http://127.0.0.1:{port}"
    ray.init(address="local", num_cpus=num_cpus, resources=resources,
             object_store_memory=object_store_mb * 2**20, log_to_driver=log_to_driver,
             include_dashboard=True, dashboard_host="127.0.0.1", dashboard_port=port)
    address = ray.get_runtime_context().gcs_address
    _EMBEDDED_CLUSTERS.add(address)
    return address


#: GCS addresses of the Ray clusters this process started (their processes share its environment)
_EMBEDDED_CLUSTERS: set[str] = set()


def worker_env() -> dict[str, Any]:
    """The ``runtime_env`` of the training workers: the variables they must be given, if any.

    Workers of a cluster this process started inherited its environment, RAY_ENV_DEFAULTS
    included, so they need none: a ``runtime_env`` would make Ray spawn every worker through its
    runtime-env setup instead of taking a pre-started one (measured: 2-3x the actor start time).
    Call it on the driver (a sweep's trials run in Ray workers, which do not know the cluster
    was embedded; they get the driver's answer).
    """
    import ray

    if ray.is_initialized() and ray.get_runtime_context().gcs_address in _EMBEDDED_CLUSTERS:
        return {}
    # the driver's own value of each (a user's choice, or our default) is what they get
    return {"env_vars": {key: os.environ.get(key, value) for key, value in RAY_ENV_DEFAULTS.items()}}

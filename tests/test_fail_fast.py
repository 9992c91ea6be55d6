"""Deterministic errors end on the driver before Ray starts (one line, exit 2), and a worker
error that no restart can cure is classified as permanent (not retried by Ray Train)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from ray.train import ControllerError

from occprophet.train.failures import PermanentTrainingError, StopOnPermanentError, is_permanent

REPO = Path(__file__).resolve().parents[1]

#: runs the CLI's main() and reports, after it returned, whether this process ever started Ray
CLI_THEN_RAY_STATE = """
import json, sys
from occprophet.cli import main
rc = main(sys.argv[1:])
ray = sys.modules.get("ray")
print(json.dumps({"rc": rc, "ray_started": bool(ray is not None and ray.is_initialized())}))
"""


def _cli(tmp_path, *argv):
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "MLFLOW_TRACKING_URI")}
    done = subprocess.run([sys.executable, "-c", CLI_THEN_RAY_STATE, *argv], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    return json.loads(done.stdout.strip().splitlines()[-1]), done.stderr


@pytest.mark.parametrize("verb", ["train", "sweep"])
def test_missing_data_root_fails_on_the_driver_in_one_line(tmp_path, verb):
    root = tmp_path / "no-such-root"
    argv = ["train"] if verb == "train" else ["sweep", str(REPO / "tune_spaces/components.yaml"),
                                              "--preset", "cpu-smoke"]
    state, stderr = _cli(tmp_path, *argv, "--set", "data.dataset=nuscenes",
                         "--set", f"data.root={root}")
    assert state == {"rc": 2, "ray_started": False}
    assert stderr.strip().splitlines() == [
        f"occprophet: error: [Errno 2] info pickle not found: '{root}/nuscenes_occ_infos_train.pkl'"]
    # nothing was created: no tracking store, no run storage
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_permanent_worker_errors_stop_the_run_and_transient_ones_are_left_to_retry():
    stop = StopOnPermanentError()
    stop.after_exception(None, {0: RuntimeError("connection reset by peer")})  # a retry may cure it
    with pytest.raises(ControllerError) as raised:
        stop.after_exception(None, {0: RuntimeError("collateral"),
                                    1: FileNotFoundError(2, "info pickle not found", "/x.pkl")})
    cause = raised.value.controller_failure
    assert isinstance(cause, PermanentTrainingError)
    assert str(cause).startswith("training worker 1: FileNotFoundError: [Errno 2] info pickle not "
                                 "found: '/x.pkl'")
    assert is_permanent(ValueError("bad label")) and not is_permanent(MemoryError())

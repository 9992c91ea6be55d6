"""``occprophet doctor`` refuses, in one line each and before any training, a Ray cluster or
an MLflow store it cannot reach (its green run and a failing training step: tests/test_jobs.py,
on a real cluster through ``ray job submit``)."""

import re
import subprocess
import sys

from ports import allocate_ports


def test_unreachable_cluster_and_store_fail_their_rows_and_skip_training(tmp_path):
    closed_ray, closed_mlflow = allocate_ports(2)     # nothing listens on either
    done = subprocess.run(
        [sys.executable, "-m", "occprophet.cli", "doctor", "--quick",
         "--address", f"127.0.0.1:{closed_ray}", "--mlflow-uri", f"http://127.0.0.1:{closed_mlflow}",
         "--storage", str(tmp_path / "runs")],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 1, done.stdout + done.stderr
    rows = {}
    for line in done.stdout.splitlines():
        match = re.match(r"^(.+?)\s+(pass|FAIL|warn|skip|info)\s+[\d.]+\s+(.*)$", line)
        if match:
            rows[match.group(1)] = (match.group(2), match.group(3))
    assert rows["ray cluster"] == ("FAIL", f"Ray cluster at 127.0.0.1:{closed_ray} unreachable: "
                                           "Connection refused"), done.stdout
    status, reason = rows["mlflow store"]
    assert status == "FAIL" and f"127.0.0.1:{closed_mlflow}" in reason, done.stdout
    for check in ("train (Ray Train)", "resume from checkpoint", "evaluate checkpoint"):
        assert rows[check][0] == "skip", done.stdout
    assert rows["generators in checkpoints"][0] == "pass"   # what needs no cluster still runs
    assert "FAILED: ray cluster, mlflow store" in done.stdout

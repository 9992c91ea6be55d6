"""The tests' waiting helper fails naming the state it waited for, never proceeds without it."""

from __future__ import annotations

import subprocess
import sys

import pytest

from waiting import exited, wait_for


def test_a_state_that_never_comes_fails_naming_it():
    with pytest.raises(AssertionError, match=r"waited \d+ s for the trial to start; it never came"):
        wait_for("the trial to start", lambda: None, limit_s=0.2, poll_s=0.05,
                 log=lambda: "driver log tail")


def test_a_dead_producer_fails_at_once_naming_it_and_its_log():
    proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    proc.wait()
    with pytest.raises(AssertionError) as failure:
        wait_for("the checkpoint of step 2", lambda: None, died=exited(proc, "the driver"),
                 log=lambda: "last lines")
    assert str(failure.value) == ("gave up waiting for the checkpoint of step 2: the driver "
                                  "exited with 3\nlast lines")


def test_the_value_of_the_state_is_returned():
    calls = iter([None, 0, "run-7"])
    assert wait_for("the parent run", lambda: next(calls), poll_s=0) == "run-7"

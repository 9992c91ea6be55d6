"""Waiting for a state, never for a time.

A test that needs a cluster up, a checkpoint registered or a trial finished polls for exactly
that state.  It fails at once when whatever should produce the state has died (naming it and
showing its log), and past a generous limit, sized for a loaded 2-core CI machine, fails naming
the state it waited for.  It never goes on because time ran out.
"""

from __future__ import annotations

import time
from typing import Callable, TypeVar

T = TypeVar("T")

#: the longest one state is awaited (seconds): a quiet 2-core machine needs a tenth of it, so
#: reaching it means the state is not coming, not that the machine is slow
PATIENCE_S = 900.0


def wait_for(what: str, condition: Callable[[], T], *, died: Callable[[], str | None] = lambda: None,
             log: Callable[[], str] = lambda: "", limit_s: float = PATIENCE_S,
             poll_s: float = 0.5) -> T:
    """Poll ``condition()`` until it returns something truthy, and return that.

    ``died()`` returns a reason (e.g. "the sweep driver exited with 1") when the state can no
    longer come; ``log()`` is appended to either failure message.
    """
    start = time.monotonic()
    while True:
        value = condition()
        if value:
            return value
        reason = died()
        if reason:
            raise AssertionError(f"gave up waiting for {what}: {reason}\n{log()}")
        waited = time.monotonic() - start
        if waited > limit_s:
            raise AssertionError(f"waited {waited:.0f} s for {what}; it never came\n{log()}")
        time.sleep(poll_s)


def exited(proc, name: str) -> Callable[[], str | None]:
    """A ``died`` callback for a ``subprocess.Popen``."""
    return lambda: None if proc.poll() is None else f"{name} exited with {proc.returncode}"

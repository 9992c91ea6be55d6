"""Which worker errors a restart can cure, and the Ray Train callback that stops on the others.

Ray Train restarts the worker group on any worker error (``FailureConfig(max_failures)``); that
cures a killed process or a lost node, not a missing file.  :class:`StopOnPermanentError` turns
a permanent worker error into a non-retried controller error, and :func:`fit` hands the driver
the worker's own message as :class:`PermanentTrainingError`.
"""

from __future__ import annotations

from ray.train import ControllerError, UserCallback

from ..tracking import ConfigMismatchError, first_line
from .errors import CheckpointError

#: errors raised the same way on every attempt: missing data (``FileNotFoundError``), bad data,
#: labels or config values (``ValueError``: Cam4DOcc data errors, config and pydantic validation
#: errors), an unusable or incompatible checkpoint, a changed config under a resumed run's name
PERMANENT_ERRORS = (FileNotFoundError, NotADirectoryError, ValueError, CheckpointError,
                    ConfigMismatchError)


class PermanentTrainingError(RuntimeError):
    """A worker failed on an error no restart can cure; the message names the rank and the cause."""


def worker_cause(error: BaseException) -> BaseException:
    """The exception the training function raised: Ray Train hands the callback a wrapper that
    carries it (with its traceback as text) in ``_base_exc``."""
    return getattr(error, "_base_exc", error)


def is_permanent(error: BaseException) -> bool:
    return isinstance(worker_cause(error), PERMANENT_ERRORS)


class StopOnPermanentError(UserCallback):
    """Ends the run without a restart when a worker's error is permanent (``PERMANENT_ERRORS``).

    Raising a ``ControllerError`` from the controller's poll is final: Ray Train's failure
    policy retries worker-group errors only.
    """

    def after_exception(self, run_context, worker_exceptions: dict[int, Exception]) -> None:
        for rank, error in sorted(worker_exceptions.items()):
            if is_permanent(error):
                cause = worker_cause(error)
                raise ControllerError(PermanentTrainingError(
                    f"training worker {rank}: {type(cause).__name__}: {first_line(cause)} "
                    "(not retried: a restart cannot cure it)"))


def fit(trainer):
    """``trainer.fit()``, raising :class:`PermanentTrainingError` for a permanent worker error."""
    try:
        return trainer.fit()
    except ControllerError as err:
        if isinstance(err.controller_failure, PermanentTrainingError):
            raise err.controller_failure from None
        raise

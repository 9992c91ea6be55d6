"""Training errors, in a module without imports: Ray Train's controller unpickles
:class:`~occprophet.train.failures.StopOnPermanentError`, and must not import torch and the
model to learn which errors are permanent."""


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: unreadable, or made by an incompatible configuration."""

"""The tracking errors, and the one-line form of any exception in our messages."""

from __future__ import annotations


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message names the URI and what to do."""


class ConfigMismatchError(TrackingError):
    """A re-opened run was logged with a different configuration (params are immutable)."""


def first_line(err: BaseException) -> str:
    """The first line of ``err``'s message (at most 500 characters), else its type's name."""
    text = str(err).strip()
    return text.splitlines()[0][:500] if text else type(err).__name__

"""Failures a user can act on: printed as one clear line, never as a traceback.

A stage or command raises a subclass of :class:`ExpectedError` for bad input, a missing key or
a wrong path; the runner and the CLI print its message (what, where, what to do) and exit
with the documented code. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class ExpectedError(Exception):
    """A documented failure whose message is the whole story (no traceback needed)."""


class TrainingFailed(ExpectedError, RuntimeError):
    """Training stopped on purpose (a diverging loss); the message says where and what to try."""


class UsageError(ExpectedError, ValueError):
    """Bad arguments or configuration (exit 64): an unknown stage, a key that cannot be used."""

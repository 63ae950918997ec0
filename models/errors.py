"""Errors every trainer raises, offline-RL and language-model alike."""

from __future__ import annotations


class DivergenceError(RuntimeError):
    """A loss or value went NaN/inf or past its configured limit; training stopped and the
    last good checkpoint is kept."""

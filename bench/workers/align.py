"""What both align workers of ``bench/align_speed.py`` share: the batch, the sequence length and
the training settings, and their arguments. Standard library only."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peers import worker_parser  # noqa: E402

BATCH_SIZE = 16
MAX_LENGTH = 32
LEARNING_RATE = {"reward": 1e-3, "dpo": 5e-4}  # our RewardConfig / DPOConfig defaults
BETA = 0.1
TASKS = ("reward", "dpo")
PHASES = ("forward", "head+loss", "backward", "clip", "optimizer", "other")  # of our step


def align_parser(side: str) -> argparse.ArgumentParser:
    """The worker's arguments: those of :func:`peers.worker_parser` and ``--task``; ours also
    takes ``--pack-tokens`` (-1: LMLoopConfig's default)."""
    parser = worker_parser(f"align worker: {side}")
    parser.add_argument("--task", choices=TASKS, required=True)
    if side == "ours":
        parser.add_argument("--pack-tokens", type=int, default=-1)
    return parser

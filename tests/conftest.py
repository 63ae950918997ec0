"""Shared test set-up: offline Hugging Face, repo root on the path, small simulated logs."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("RLPIPE_ANON_KEY", "rlpipe-test-key")
os.environ.setdefault("OMP_NUM_THREADS", "1")  # tiny torch ops crawl when 2 threads contend
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT

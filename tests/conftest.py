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


def pytest_collection_modifyitems(items) -> None:
    """The clean-clone test (``make demo`` in a fresh clone: minutes) first, so one pytest-xdist
    process starts on it while the other runs everything else."""
    items.sort(key=lambda item: item.path.name != "test_clean_clone.py")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def tiny_dag(tmp_path_factory) -> Path:
    """The whole DAG at test size, run once uninterrupted: its config file (the store is the
    ``store`` directory beside it). Tests read it; one that writes must copy it first."""
    from pipeline.cli import main
    from tests._lm import tiny_pipeline_toml

    config = tmp_path_factory.mktemp("tiny-dag") / "pipeline.toml"
    config.write_text(tiny_pipeline_toml(config.parent / "store"))
    assert main(["run", "--config", str(config)]) == 0
    return config

"""Shared test set-up: offline Hugging Face, repo root on the path, small simulated logs, and
every Ray instance the suite starts under one temp directory of its own, checked at the end."""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("RLPIPE_ANON_KEY", "rlpipe-test-key")
os.environ.setdefault("OMP_NUM_THREADS", "1")  # tiny torch ops crawl when 2 threads contend
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


RAY_ROOT = pytest.StashKey[Path]()
RAY_ROOT_INPUT = "rlpipe_ray_root"
RAY_LEFT_GRACE_S = 30.0


def pytest_configure(config) -> None:
    """``RAY_TMPDIR`` is a directory of this pytest process's own (short: Ray's socket paths
    live under it) in one root that the controller makes and hands to its xdist workers; every
    Ray instance the tests start, in this process or in the ones it spawns, is under it."""
    workerinput = getattr(config, "workerinput", None)
    if workerinput is None:
        root, name = Path(tempfile.mkdtemp(prefix="rlray-")), "main"
    else:
        root, name = Path(workerinput[RAY_ROOT_INPUT]), workerinput["workerid"]
    config.stash[RAY_ROOT] = root
    (root / name).mkdir()
    os.environ["RAY_TMPDIR"] = str(root / name)


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node) -> None:
    node.workerinput[RAY_ROOT_INPUT] = str(node.config.stash[RAY_ROOT])


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session) -> None:
    """In the controller, after the xdist workers are gone: the run fails, naming each, if a
    process of a Ray instance the suite started is still alive ``RAY_LEFT_GRACE_S`` later;
    those are killed."""
    if hasattr(session.config, "workerinput"):
        return
    from models.distributed import end_processes

    root = session.config.stash[RAY_ROOT]
    left = end_processes(root, RAY_LEFT_GRACE_S)
    if left:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        reporter.write_sep("=", f"Ray processes the tests left running under {root}", red=True)
        for process in left:
            reporter.write_line(f"{process[:200]}  (killed)")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_unconfigure(config) -> None:
    if not hasattr(config, "workerinput"):
        shutil.rmtree(config.stash[RAY_ROOT], ignore_errors=True)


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


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[Path]:
    """A local Ray instance with 2 CPUs for a module's tests (its session directory); once they
    are done, passed, failed or timed out, it is stopped and no process of it may be left."""
    from models.distributed import init_local_ray, ray_processes, stop_ray

    session = init_local_ray(2)
    yield session
    stop_ray()
    assert ray_processes(session) == {}

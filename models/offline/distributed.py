"""Data-parallel training of the offline learners (torch.distributed, gloo on CPU; launched by
Ray Train's ``TorchTrainer``).

Every one of the W workers builds the same algorithm from the same seed and draws the same
global batch of B rows from the same generator, then computes its loss on its own B/W rows;
``optimise`` averages the gradients over the workers (all-reduce), so every worker takes the
update a single process takes on the whole batch, and the weights stay equal everywhere. The
logged metrics are averaged over the workers the same way. Equal up to the order of float
additions, with one exception: a masked TD mean (rows without a next observation) is taken per
shard, so shards with different numbers of masked rows weigh them slightly differently.

A SIGKILLed run's workers train on, checkpointing into the shared resume state, for the seconds
Ray takes to notice; ``run_data_parallel``'s owner lock makes the next run wait for them.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safetensors.torch import load_file, save_file

from models.distributed import run_data_parallel, world
from models.offline.policy import OfflinePolicy
from models.offline.train import TrainResult, fit
from models.state import SNAPSHOTS_FILE, flatten_snapshots, unflatten_snapshots

RESULT_FILE = "result.json"


@dataclass(frozen=True)
class DataParallelResult:
    """What rank 0 trained (its policy, snapshots and last metrics, as ``fit`` returns them),
    and the seconds ``fit`` took inside the workers (rank 0's clock: the training alone,
    without Ray Train's start-up and shut-down)."""

    result: TrainResult  # without the algorithm
    train_seconds: float

    @property
    def policy(self):
        return self.result.policy


def _train_worker(job: dict[str, Any]) -> None:
    """Ray Train's per-worker loop: the usual ``fit`` on every rank (each resuming from the
    shared ``resume_dir``); rank 0 writes the checkpoints, the metric log, the policy into
    ``out``, and its snapshots, last metrics and time into Ray Train's run directory."""
    rank, _ = world()
    out, run_dir = Path(job["out"]), Path(job["run_dir"])
    metrics = job["metrics_path"] if rank == 0 else None
    start = time.perf_counter()
    result = fit(job["algo"], job["data"], job["config"], job["loop"], metrics, job["resume_dir"])
    seconds = time.perf_counter() - start
    if rank != 0:
        return
    result.policy.save_pretrained(out)
    save_file(flatten_snapshots(result.snapshots), run_dir / SNAPSHOTS_FILE)
    summary = {
        "steps": result.steps,
        "resumed_from": result.resumed_from,
        "last_metrics": result.last_metrics,
        "train_seconds": seconds,
    }
    (run_dir / RESULT_FILE).write_text(json.dumps(summary))


def _load_result(out: Path, run_dir: Path) -> DataParallelResult:
    summary = json.loads((run_dir / RESULT_FILE).read_text())
    result = TrainResult(
        OfflinePolicy.from_pretrained(out),
        None,
        summary["steps"],
        summary["resumed_from"],
        summary["last_metrics"],
        unflatten_snapshots(load_file(run_dir / SNAPSHOTS_FILE)),
    )
    return DataParallelResult(result, summary["train_seconds"])


def fit_data_parallel(
    algo: str,
    data,
    config,
    loop,
    workers: int,
    out: Path,
    storage: Path | None = None,
    metrics_path: Path | None = None,
    resume_dir: Path | None = None,
    address: str | None = None,
) -> DataParallelResult:
    """Train ``algo`` with ``workers`` Ray Train workers (one CPU each), as ``fit`` would in
    one process: rank 0's policy is saved into ``out`` and its metric log is ``metrics_path``
    (default ``out/metrics.jsonl``); with ``resume_dir`` training resumes from and
    checkpoints into it. ``out``, ``storage`` (Ray Train's run directory, default ``out/ray``)
    and ``resume_dir`` must be on a filesystem every node sees; ``address``: the Ray cluster's
    (default: a local instance). Waits (up to ``CLAIM_TIMEOUT_S``) for the workers of an
    earlier run on the same ``storage`` to exit."""
    out.mkdir(parents=True, exist_ok=True)
    run_dir = Path(storage or out / "ray")
    job = {
        "algo": algo,
        "data": data,
        "config": config,
        "loop": loop,
        "out": str(out),
        "run_dir": str(run_dir),
        "metrics_path": metrics_path or out / "metrics.jsonl",
        "resume_dir": resume_dir,
    }
    run_data_parallel(_train_worker, job, workers, run_dir, address)
    return _load_result(out, run_dir)

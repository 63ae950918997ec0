"""Scale-out: ingest with 1 and 2 workers, local and on Ray, and offline training on 1 and 2
data-parallel Ray Train workers, all on the same inputs in one run.

Ingest (each measurement in a fresh subprocess, ``bench/ingest.py``'s children): the raw
``mcap`` + ``orjson`` decode of every message (the baseline), then ``run_ingest`` with
``workers`` = 1 and 2 on the local process pool and 2 on Ray (a local Ray instance started
inside the measurement, so its start-up is included). From the local times it fits
t(N) = serial + parallel/N (t1 = s + p, t2 = s + p/2), prints the per-worker rate and Ray's
fixed overhead (Ray's time minus the local pool's at 2 workers), and projects events/s to
N workers. Target (issue 15): ingest with 2 workers ≥ 1.0× the single-process raw decode.

Training: discrete CQL on the same CartPole-v1 transitions (20,000 rows, mixed behaviour) and
the same global batch, steps/s in one process and on 2 Ray Train workers (DDP, gloo), each
timed around ``fit`` inside the process that trains (Ray Train's start-up reported apart).

    .venv/bin/python bench/scale.py [--steps 1000000] [--files 8] [--train-steps 2000]

Always exits 0; a missed target prints ``TARGET MISSED: ...``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import ingest as ingest_bench  # noqa: E402  (bench/ingest.py: the measurement children)

PROJECTED_WORKERS = (4, 8, 16)
INGEST_TARGET = 1.0


def measure_ingest(logdir: Path, workers: int, engine: str) -> ingest_bench.Measurement:
    with tempfile.TemporaryDirectory(prefix="rlpipe-bench-scale-") as scratch:
        args = ["--child", "ingest", "--logdir", str(logdir), "--scratch", scratch]
        return ingest_bench._measure([*args, "--workers", str(workers), "--engine", engine])


def ingest_table(logdir: Path) -> list[str]:
    ingest_bench.say("baseline: raw mcap + orjson decode")
    baseline = ingest_bench._measure(["--child", "baseline", "--logdir", str(logdir)])
    runs = {}
    for workers, engine in ((1, "local"), (2, "local"), (2, "ray")):
        ingest_bench.say(f"ingest: {workers} worker(s), {engine}")
        runs[(workers, engine)] = measure_ingest(logdir, workers, engine)
    events = runs[(1, "local")].events
    print(f"\ningest of {events:,} events ({logdir}); baseline {baseline.events_per_s:,.0f}/s")
    print(f"{'run':<16}{'seconds':>9}{'events/s':>12}{'vs raw decode':>15}{'CPU s':>8}")
    print(f"{'raw decode':<16}{baseline.seconds:>9.1f}{baseline.events_per_s:>12,.0f}{1:>15.2f}")
    for (workers, engine), m in runs.items():
        ratio = m.events_per_s / baseline.events_per_s
        name = f"{engine}, {workers} worker{'s' * (workers > 1)}"
        print(f"{name:<16}{m.seconds:>9.1f}{m.events_per_s:>12,.0f}{ratio:>15.2f}{m.cpu_s:>8.1f}")
    t1, t2 = runs[(1, "local")].seconds, runs[(2, "local")].seconds
    parallel = max(0.0, 2.0 * (t1 - t2))
    serial = max(0.0, t1 - parallel)
    overhead = runs[(2, "ray")].seconds - t2
    print(
        f"\nfit t(N) = {serial:.1f} s serial + {parallel:.1f} s / N; per-worker rate "
        f"{events / max(parallel, 1e-9):,.0f} events/s of the parallel part; Ray's fixed "
        f"overhead at 2 workers {overhead:+.1f} s"
    )
    for n in PROJECTED_WORKERS:
        local = events / (serial + parallel / n)
        ray = events / (serial + parallel / n + max(overhead, 0.0))
        print(f"  projected {n:>2} workers: {local:>10,.0f} events/s local, {ray:>10,.0f} on Ray")
    missed = []
    ratio = runs[(2, "local")].events_per_s / baseline.events_per_s
    if ratio < INGEST_TARGET:
        missed.append(
            f"ingest with 2 workers at {ratio:.2f}x the raw decode (target {INGEST_TARGET:.1f}x)"
        )
    return missed


def training_table(steps: int) -> list[str]:
    import torch

    from models.distributed import init_local_ray
    from models.offline.config import CQLConfig, LoopConfig
    from models.offline.control_datasets import make_control_dataset
    from models.offline.distributed import fit_data_parallel
    from models.offline.train import fit

    torch.set_num_threads(1)
    data = make_control_dataset("CartPole-v1", "mixed", 20_000, seed=0)
    config = CQLConfig(hidden_sizes=[256, 256], batch_size=512)
    every = max(1, steps // 10)
    loop = LoopConfig(steps=steps, log_every=every, checkpoint_every=every, seed=0)
    start = time.perf_counter()
    fit("cql", data, config, loop)
    single = time.perf_counter() - start
    import ray

    init_local_ray(2)
    start = time.perf_counter()
    run = fit_data_parallel("cql", data, config, loop, 2, Path(tempfile.mkdtemp()))
    startup = time.perf_counter() - start - run.train_seconds
    parallel = run.train_seconds
    ray.shutdown()
    print(f"\ntraining: discrete CQL, 256x256, global batch 512, {steps} steps")
    print(f"  1 process:              {steps / single:8.1f} steps/s")
    print(
        f"  2 Ray Train workers:    {steps / max(parallel, 1e-9):8.1f} steps/s "
        f"({single / max(parallel, 1e-9):.2f}x, timed inside the workers; Ray Train's start-up "
        f"and shut-down took {startup:.1f} s more)"
    )
    return []


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1_000_000, help="interaction.step records")
    parser.add_argument("--files", type=int, default=8, help="MCAP files")
    parser.add_argument("--train-steps", type=int, default=2000, help="CQL gradient steps")
    parser.add_argument("--keep", type=Path, default=None, help="keep/reuse the logs in DIR")
    args = parser.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="rlpipe-bench-scale-logs-"))
    logdir = root / str(args.steps)
    ingest_bench.ensure_logs(logdir, args.steps, args.files)
    missed = ingest_table(logdir) + training_table(args.train_steps)
    from peers import print_targets

    print_targets(missed)


if __name__ == "__main__":
    main()

"""Ingest throughput and peak memory against the cost of just reading the logs.

For a small and a large simulated log directory (MCAP, zstd, 8 files) it measures, each in
its own fresh subprocess so that peak RSS is that measurement's alone:

- baseline: every message read with ``mcap``'s default reader and its JSON payload decoded
  with ``orjson`` — the floor any MCAP/JSON ingest pays;
- ingest: ``pipeline.io.ingest.run_ingest`` end to end (scan, join, assemble, datasets
  written), events = every record it read.

Why: ingest must stay within a small factor of reading the input (ratio ingest/baseline
≥ 0.5) and its memory must be bounded by partition size, not input size (peak RSS
≤ 1024 MiB and not growing from the small to the large size). Pool workers are separate
processes, so the ingest RSS is max(own peak, peak of the waited-for worker processes).

    .venv/bin/python bench/ingest.py [--steps 1000000] [--small-steps 250000]
                                     [--files 8] [--workers 2] [--keep DIR]

Always exits 0; a missed target prints a ``TARGET MISSED: ...`` line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from peers import print_targets, sayer

# Only the standard library (and peers, which is stdlib only) is imported at module level: each
# measurement child imports just what it measures, so its peak RSS is not inflated by the other
# side's imports.
say = sayer("ingest")

STEPS_PER_SESSION = 7.5  # mean session length of the simulator with max_steps = 20
MIN_RATIO = 0.5
MAX_RSS_MIB = 1024.0
MAX_RSS_GROWTH = 1.25
ANON_KEY = "bench-ingest-key"


@dataclass(frozen=True)
class Measurement:
    """One child's result: events handled, seconds taken, CPU seconds used (its own and its
    kids'), peak RSS (MiB) of it and its kids."""

    events: int
    seconds: float
    rss_self_mib: float
    rss_children_mib: float
    rss_children_hwm_mib: float = 0.0
    cpu_s: float = 0.0

    @property
    def events_per_s(self) -> float:
        return self.events / self.seconds if self.seconds > 0 else float("inf")

    @property
    def rss_mib(self) -> float:
        return max(self.rss_self_mib, self.rss_children_mib)


@dataclass(frozen=True)
class SizeResult:
    """Both measurements of one log directory."""

    requested_steps: int
    steps: int
    baseline: Measurement
    ingest: Measurement | None
    ingest_error: str | None = None


def _peak_rss_mib(who: int) -> float:
    # Linux reports ru_maxrss in KiB.
    return resource.getrusage(who).ru_maxrss / 1024.0


class ChildPeakSampler(threading.Thread):
    """Samples the VmHWM (own peak RSS) of this process's child processes until stopped.

    ru_maxrss of a child starts from its parent's peak at the time it was spawned (exec
    keeps it), so RUSAGE_CHILDREN only bounds the workers' peak from above; VmHWM is the
    peak of the worker's own address space. Sampling misses at most the last interval.
    """

    def __init__(self, interval_s: float = 0.05) -> None:
        super().__init__(daemon=True)
        self.interval_s = interval_s
        self.peak_kib = 0
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.wait(self.interval_s):
            for pid in _child_pids():
                self.peak_kib = max(self.peak_kib, _vm_hwm_kib(pid))

    def stop(self) -> float:
        """Stop sampling; the peak seen, in MiB."""
        self._done.set()
        self.join()
        return self.peak_kib / 1024.0


def _child_pids() -> list[int]:
    pids = []
    for children in Path("/proc/self/task").glob("*/children"):
        try:
            pids.extend(int(p) for p in children.read_text().split())
        except OSError:
            continue
    return pids


def _vm_hwm_kib(pid: int) -> int:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0  # exited between listing and reading
    for line in status.splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    return 0


def _cpu_s() -> float:
    """User + system CPU seconds of this process and of its children it has waited for."""
    usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    return sum(u.ru_utime + u.ru_stime for u in usage)


def _report(events: int, seconds: float, cpu_s: float, children_hwm_mib: float = 0.0) -> None:
    """Print the child's result as one JSON line on stdout (the parent reads the last line)."""
    result = {
        "events": events,
        "seconds": seconds,
        "rss_self_mib": _peak_rss_mib(resource.RUSAGE_SELF),
        "rss_children_mib": _peak_rss_mib(resource.RUSAGE_CHILDREN),
        "rss_children_hwm_mib": children_hwm_mib,
        "cpu_s": cpu_s,
    }
    print(json.dumps(result), flush=True)


def measure_baseline(logdir: Path) -> None:
    """Child: read every MCAP message with default options and decode its JSON payload."""
    import orjson
    from mcap.reader import make_reader

    files = sorted(logdir.rglob("*.mcap"))
    cpu_start, start = _cpu_s(), time.perf_counter()
    events = 0
    for path in files:
        with open(path, "rb") as fh:
            for _schema, _channel, message in make_reader(fh).iter_messages():
                orjson.loads(message.data)
                events += 1
    _report(events, time.perf_counter() - start, _cpu_s() - cpu_start)


def measure_ingest(logdir: Path, scratch: Path, workers: int, engine: str = "local") -> None:
    """Child: the full ingest of ``logdir`` (datasets written under ``scratch``); with
    ``engine = "ray"`` the time includes starting a local Ray instance."""
    from pipeline.config import IngestConfig, RewardSpec
    from pipeline.io.ingest import IngestInputs, run_ingest

    inputs = IngestInputs.from_specs([str(logdir)], root=logdir)
    sampler = ChildPeakSampler()
    sampler.start()
    cpu_start, start = _cpu_s(), time.perf_counter()
    manifest = run_ingest(
        inputs,
        IngestConfig(workers=workers),
        RewardSpec(),
        out=scratch / "out",
        work=scratch / "work",
        engine=engine,
    )
    seconds, cpu_s = time.perf_counter() - start, _cpu_s() - cpu_start
    workers_hwm_mib = sampler.stop()
    events = sum(t.get("read", 0) for t in manifest["totals"].values())
    _report(events, seconds, cpu_s, workers_hwm_mib)


def sessions_for(steps: int) -> int:
    """Sessions that write about ``steps`` interaction.step records."""
    return math.ceil(steps / STEPS_PER_SESSION)


def simulate(logdir: Path, steps: int, files: int) -> None:
    """Child: simulate about ``steps`` interaction.step records into ``logdir``."""
    from pipeline.config import RewardSpec, SimulateConfig
    from pipeline.simulate.generate import simulate_logs

    config = SimulateConfig(
        sessions=sessions_for(steps),
        users=2000,
        files=files,
        format="mcap",
        compression="zstd",
        prompts=200,
        pairs=1000,
    )
    simulate_logs(logdir, config, RewardSpec())


def ensure_logs(logdir: Path, steps: int, files: int) -> int:
    """Simulate ``steps`` steps into ``logdir`` unless it holds a simulation; the steps written."""
    manifest_path = logdir / "simulation.json"
    if not manifest_path.exists():
        say(f"simulating {sessions_for(steps)} sessions (~{steps:,} steps) into {logdir}")
        _run_child(
            [
                "--child",
                "simulate",
                "--logdir",
                str(logdir),
                "--steps",
                str(steps),
                "--files",
                str(files),
            ]
        )
    manifest = json.loads(manifest_path.read_text())
    written_files = len(manifest["files"])
    if written_files != files:
        say(f"note: reusing {logdir} with {written_files} files, not --files {files}")
    return int(manifest["counts"]["episodes"]["steps"])


def _run_child(args: list[str]) -> str:
    """Run this script in a fresh interpreter with ``args``; the last line of its stdout.

    On Linux a child's ru_maxrss starts from its parent's peak (exec keeps it), so this
    parent stays small: it imports only the standard library and simulates in a child too.
    """
    env = {
        **os.environ,
        "RLPIPE_ANON_KEY": ANON_KEY,
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
    }
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), *args],
        env=env,
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-15:])
        raise RuntimeError(f"child {' '.join(args)} exited {proc.returncode}:\n{tail}")
    lines = proc.stdout.strip().splitlines()
    return lines[-1] if lines else ""


def _measure(args: list[str]) -> Measurement:
    return Measurement(**json.loads(_run_child(args)))


def bench_size(root: Path, steps: int, args: argparse.Namespace) -> SizeResult:
    """Simulate (or reuse) the logs of one size and measure baseline and ingest on them."""
    logdir = root / str(steps)
    actual = ensure_logs(logdir, steps, args.files)
    say(f"{steps}: baseline read of {actual} steps")
    baseline = _measure(["--child", "baseline", "--logdir", str(logdir)])
    say(f"{steps}: full ingest, workers={args.workers}")
    with tempfile.TemporaryDirectory(prefix="rlpipe-bench-ingest-") as scratch:
        try:
            ingest = _measure(
                [
                    "--child",
                    "ingest",
                    "--logdir",
                    str(logdir),
                    "--scratch",
                    scratch,
                    "--workers",
                    str(args.workers),
                ]
            )
        except RuntimeError as exc:
            return SizeResult(steps, actual, baseline, None, str(exc))
    return SizeResult(steps, actual, baseline, ingest)


def _row(result: SizeResult) -> list[str]:
    b, i = result.baseline, result.ingest
    na = "-"
    return [
        f"{result.requested_steps:,}",
        f"{result.steps:,}",
        f"{b.events:,}",
        f"{i.events:,}" if i else na,
        f"{b.events_per_s:,.0f}",
        f"{i.events_per_s:,.0f}" if i else na,
        f"{i.events_per_s / b.events_per_s:.3f}" if i else na,
        f"{b.cpu_s:.1f}",
        f"{i.cpu_s:.1f}" if i else na,
        f"{b.rss_mib:.0f}",
        f"{i.rss_self_mib:.0f}" if i else na,
        f"{i.rss_children_mib:.0f}" if i else na,
        f"{i.rss_children_hwm_mib:.0f}" if i else na,
        f"{i.rss_mib:.0f}" if i else na,
    ]


HEADER = [
    "size",
    "steps",
    "events(base)",
    "events(ingest)",
    "base ev/s",
    "ingest ev/s",
    "ratio",
    "base cpu s",
    "ingest cpu s",
    "base RSS",
    "ingest self",
    "workers rusage",
    "workers hwm",
    "ingest RSS",
]


def print_table(results: list[SizeResult]) -> None:
    """Aligned table; RSS columns in MiB (ingest RSS = max(self, workers))."""
    rows = [HEADER, *(_row(r) for r in results)]
    widths = [max(len(row[c]) for row in rows) for c in range(len(HEADER))]
    for row in rows:
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)))
    print(
        "(RSS in MiB. ratio = ingest ev/s / base ev/s. cpu s = user + system CPU seconds of the\n"
        " measurement, pool workers included: on a busy machine it moves less than the rates.\n"
        " ingest self = ru_maxrss of the ingest process; workers rusage = RUSAGE_CHILDREN\n"
        " ru_maxrss of its pool workers, which starts from the ingest process's RSS when they\n"
        " were spawned; workers hwm = sampled VmHWM, the workers' own peak; ingest RSS =\n"
        " max(self, workers rusage).)"
    )


def check_targets(small: SizeResult, large: SizeResult) -> list[str]:
    """Print the targets and their verdicts; return the missed ones."""
    missed = []
    print(
        f"\ntargets: ratio >= {MIN_RATIO}, ingest RSS <= {MAX_RSS_MIB:.0f} MiB, "
        f"RSS {large.requested_steps:,}/{small.requested_steps:,} <= {MAX_RSS_GROWTH}"
    )
    for r in (small, large):
        if r.ingest is None:
            missed.append(f"{r.requested_steps:,}: ingest failed: {r.ingest_error}")
            continue
        if r.ingest.events != r.baseline.events:
            print(
                f"note: {r.requested_steps:,}: ingest read {r.ingest.events:,} events, "
                f"baseline {r.baseline.events:,}"
            )
        ratio = r.ingest.events_per_s / r.baseline.events_per_s
        if ratio < MIN_RATIO:
            missed.append(f"{r.requested_steps:,}: ratio {ratio:.3f} < {MIN_RATIO}")
        if r.ingest.rss_mib > MAX_RSS_MIB:
            missed.append(
                f"{r.requested_steps:,}: ingest RSS {r.ingest.rss_mib:.0f} MiB > {MAX_RSS_MIB:.0f}"
            )
    if small.ingest and large.ingest:
        growth = large.ingest.rss_mib / small.ingest.rss_mib
        verdict = "bounded" if growth <= MAX_RSS_GROWTH else "GROWING"
        print(
            f"ingest RSS ratio {large.requested_steps:,}/{small.requested_steps:,}: "
            f"{growth:.2f} ({verdict})"
        )
        if growth > MAX_RSS_GROWTH:
            missed.append(f"ingest RSS grows {growth:.2f}x > {MAX_RSS_GROWTH} from small to large")
    print_targets(missed)
    return missed


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Ingest events/s and peak RSS vs. a plain mcap+orjson read, at two sizes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--steps", type=int, default=1_000_000, help="interaction.step records, large size"
    )
    parser.add_argument(
        "--small-steps", type=int, default=250_000, help="interaction.step records, small size"
    )
    parser.add_argument("--files", type=int, default=8, help="MCAP files per log directory")
    parser.add_argument("--workers", type=int, default=2, help="IngestConfig.workers")
    parser.add_argument(
        "--keep",
        type=Path,
        metavar="DIR",
        help="keep the simulated logs in DIR/<steps> and reuse them on the next run",
    )
    # Internal: what a child process of this script does.
    parser.add_argument(
        "--child", choices=("simulate", "baseline", "ingest"), help=argparse.SUPPRESS
    )
    parser.add_argument("--logdir", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--scratch", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--engine", default="local", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def run_bench(args: argparse.Namespace, root: Path) -> None:
    results = [bench_size(root, n, args) for n in (args.small_steps, args.steps)]
    print(f"\ningest benchmark: {args.files} MCAP files (zstd), workers={args.workers}")
    print_table(results)
    check_targets(*results)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.child == "simulate":
        simulate(args.logdir, args.steps, args.files)
        return 0
    if args.child == "baseline":
        measure_baseline(args.logdir)
        return 0
    if args.child == "ingest":
        measure_ingest(args.logdir, args.scratch, args.workers, args.engine)
        return 0
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        run_bench(args, args.keep)
    else:
        with tempfile.TemporaryDirectory(prefix="rlpipe-bench-logs-") as root:
            run_bench(args, Path(root))
    return 0


if __name__ == "__main__":
    sys.exit(main())

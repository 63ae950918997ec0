"""Gradient steps/s of our CQL, IQL, TD3+BC and BCQ against d3rlpy 2.8.1 at equal network sizes.

Seven cases: discrete CQL (Double DQN + CQL(H)), continuous CQL (SAC + CQL(H), twin critics,
10 sampled actions per source), discrete IQL, continuous IQL, TD3+BC, discrete BCQ and
continuous BCQ (10 VAE proposals per state); every MLP 256×256, batch 256. d3rlpy's
counterparts are ``DiscreteCQL`` (n_critics=1), ``CQL`` (n_critics=2, n_action_samples=10,
fixed α like ours), ``IQL`` (n_critics=2), ``TD3PlusBC``, ``DiscreteBCQ`` (separate Q and
imitator networks like ours, share_encoder=False) and ``BCQ`` (n_action_samples=10 like ours;
its default is 100); it has no discrete IQL.

Both sides train on the same synthetic data (fixed seed; 100 episodes of 1000 steps, obs dim
17, 6-dim actions in [-1, 1] or 4 discrete actions) and each runs in its own long-lived child
process with the same thread count: ours with this venv (``models.offline``:
``ReplayTensors.sample`` + ``update``, the body of ``fit``'s loop), d3rlpy with a separate venv
that this script creates when it is missing (``MDPDataset.sample_transition_batch`` +
``update``, the body of d3rlpy's ``fit`` loop). A timed step is one batch sampled and one
update; dataset construction and a warm-up are excluded. The parent alternates the two sides
(ours, d3rlpy, ours, ...) for ``--repeats`` rounds of ``--steps`` steps and reports medians,
because a shared 2-core machine is noisy.

Target: ours ≥ 2× d3rlpy's steps/s in every case that has a baseline (issues 31 and 33).

    .venv/bin/python bench/offline_speed.py [--steps 200] [--repeats 3] [--threads 1]
                                            [--quick] [--d3rlpy-venv DIR]

Always exits 0; a missed target prints a ``TARGET MISSED: ...`` line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Only the standard library at module level: the d3rlpy venv runs this same file as its
# worker, and it has neither the project nor its dependencies.
sys.path.insert(0, str(Path(__file__).resolve().parent))

from peers import (  # noqa: E402
    Worker,
    ensure_venv,
    fmt,
    gemm_peak,
    median,
    print_targets,
    sayer,
)

say = sayer("offline_speed")

D3RLPY_REQUIREMENTS = ("torch==2.13.0", "d3rlpy==2.8.1")  # torch first, then pinned
D3RLPY_VERSION = "2.8.1"
DEFAULT_VENV = Path.home() / ".cache" / "rlpipe-bench" / "d3rlpy-venv"
MIN_RATIO = 2.0  # issues 31 and 33: ≥ 2× d3rlpy in every case

HIDDEN = [256, 256]
BATCH_SIZE = 256
N_ACTION_SAMPLES = 10
OBS_DIM = 17
ACTION_DIM = 6
N_ACTIONS = 4
EPISODES = 100
EPISODE_STEPS = 1000
CASES = (
    ("cql", "discrete"),
    ("cql", "continuous"),
    ("iql", "discrete"),
    ("iql", "continuous"),
    ("td3bc", "continuous"),
    ("bcq", "discrete"),
    ("bcq", "continuous"),
)
HAS_BASELINE = {case: case != ("iql", "discrete") for case in CASES}


@dataclass(frozen=True)
class Timing:
    """One timed run of a worker: ``steps`` steps in ``seconds``, ``sample_s`` of it sampling."""

    steps: int
    seconds: float
    sample_s: float

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds

    @property
    def updates_per_s(self) -> float:
        return self.steps / (self.seconds - self.sample_s)


# ---- data ------------------------------------------------------------------------------------
def write_dataset(path: Path, kind: str, seed: int) -> None:
    """Synthetic episodes, stored as d3rlpy wants them: every observation row with its action
    and reward, ``timeouts`` on each episode's last row (so it adds no transition)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    rows = EPISODES * (EPISODE_STEPS + 1)
    if kind == "discrete":
        action = rng.integers(0, N_ACTIONS, rows).astype(np.int64)
    else:
        action = rng.uniform(-1.0, 1.0, (rows, ACTION_DIM)).astype(np.float32)
    timeouts = np.zeros(rows, np.float32)
    timeouts[EPISODE_STEPS :: EPISODE_STEPS + 1] = 1.0
    np.savez(
        path,
        observations=rng.standard_normal((rows, OBS_DIM), dtype=np.float32),
        actions=action,
        rewards=rng.standard_normal(rows, dtype=np.float32),
        terminals=np.zeros(rows, np.float32),
        timeouts=timeouts,
    )


def _ours(algo: str, kind: str, arrays: Any, seed: int) -> tuple[Callable, Callable]:
    """Our sampler and update: ``ReplayTensors.sample`` and ``make_algorithm(...).update``."""
    import numpy as np
    import torch

    from models.offline.config import BCQConfig, CQLConfig, IQLConfig, TD3BCConfig
    from models.offline.data import ActionSpace, Transitions
    from models.offline.replay import ObsNormaliser, ReplayTensors
    from models.offline.runtime import keep_large_allocations
    from models.offline.train import make_algorithm

    keep_large_allocations()  # what fit() does before training

    if kind == "discrete":
        space = ActionSpace("discrete", n=N_ACTIONS)
    else:
        space = ActionSpace(
            "continuous", dim=ACTION_DIM, low=(-1.0,) * ACTION_DIM, high=(1.0,) * ACTION_DIM
        )
    episode_row = np.arange(EPISODES * (EPISODE_STEPS + 1)).reshape(EPISODES, -1)
    rows, next_rows = episode_row[:, :-1].ravel(), episode_row[:, 1:].ravel()
    obs = arrays["observations"]
    n = rows.size
    data = Transitions(
        obs=obs[rows],
        action=arrays["actions"][rows],
        reward=arrays["rewards"][rows],
        next_obs=obs[next_rows],
        terminated=np.zeros(n, bool),
        truncated=np.isin(next_rows, episode_row[:, -1]),
        has_next_obs=np.ones(n, bool),
        episode=np.repeat(np.arange(EPISODES), EPISODE_STEPS),
        action_space=space,
    )
    common = {"hidden_sizes": HIDDEN, "batch_size": BATCH_SIZE}
    if algo == "cql":
        config = CQLConfig(**common, n_action_samples=N_ACTION_SAMPLES)
    elif algo == "td3bc":
        config = TD3BCConfig(**common)
    elif algo == "bcq":
        config = BCQConfig(**common, n_action_samples=N_ACTION_SAMPLES)
    else:
        config = IQLConfig(**common)
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    replay = ReplayTensors(data, ObsNormaliser.fit(data.obs, config.normalise_obs), 1.0)
    algorithm = make_algorithm(algo, OBS_DIM, space, config, generator)
    return (lambda: replay.sample(BATCH_SIZE, generator)), algorithm.update


def _d3rlpy(algo: str, kind: str, arrays: Any, seed: int) -> tuple[Callable, Callable]:
    """d3rlpy's sampler and update: ``sample_transition_batch`` and ``algo.update``."""
    import d3rlpy

    d3rlpy.seed(seed)
    discrete = kind == "discrete"
    dataset = d3rlpy.dataset.MDPDataset(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"],
        timeouts=arrays["timeouts"],
        action_space=d3rlpy.constants.ActionSpace.DISCRETE
        if discrete
        else d3rlpy.constants.ActionSpace.CONTINUOUS,
        action_size=N_ACTIONS if discrete else ACTION_DIM,
    )
    encoder = d3rlpy.models.VectorEncoderFactory(hidden_units=HIDDEN)
    if algo == "cql" and discrete:
        config = d3rlpy.algos.DiscreteCQLConfig(
            batch_size=BATCH_SIZE, encoder_factory=encoder, n_critics=1, alpha=1.0
        )
    elif algo == "cql":
        config = d3rlpy.algos.CQLConfig(
            batch_size=BATCH_SIZE,
            actor_encoder_factory=encoder,
            critic_encoder_factory=encoder,
            n_critics=2,
            n_action_samples=N_ACTION_SAMPLES,
            conservative_weight=5.0,
            alpha_learning_rate=0.0,
        )
    elif algo == "td3bc":
        config = d3rlpy.algos.TD3PlusBCConfig(
            batch_size=BATCH_SIZE,
            actor_encoder_factory=encoder,
            critic_encoder_factory=encoder,
            n_critics=2,
            alpha=2.5,
            update_actor_interval=2,
        )
    elif algo == "bcq" and discrete:
        config = d3rlpy.algos.DiscreteBCQConfig(
            batch_size=BATCH_SIZE,
            encoder_factory=encoder,
            n_critics=1,
            action_flexibility=0.3,
            share_encoder=False,
        )
    elif algo == "bcq":
        config = d3rlpy.algos.BCQConfig(
            batch_size=BATCH_SIZE,
            actor_encoder_factory=encoder,
            critic_encoder_factory=encoder,
            imitator_encoder_factory=encoder,
            n_critics=2,
            n_action_samples=N_ACTION_SAMPLES,
            action_flexibility=0.05,
        )
    else:
        config = d3rlpy.algos.IQLConfig(
            batch_size=BATCH_SIZE,
            actor_encoder_factory=encoder,
            critic_encoder_factory=encoder,
            value_encoder_factory=encoder,
            n_critics=2,
        )
    learner = config.create(device="cpu:0")
    learner.build_with_dataset(dataset)
    return (lambda: dataset.sample_transition_batch(BATCH_SIZE)), learner.update


def serve(args: argparse.Namespace) -> None:
    """Worker: build one side, say ready, then time ``N`` steps for every ``N`` read on stdin.

    The protocol uses a duplicate of the original stdout; fd 1 is pointed at stderr so that
    library logging cannot interleave with it.
    """
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    arrays = dict(np.load(args.data))
    build = _ours if args.worker == "ours" else _d3rlpy
    sample, update = build(args.algo, args.action, arrays, args.seed)
    proto.write("ready\n")
    for line in sys.stdin:
        steps = int(line)
        sample_s = 0.0
        start = time.perf_counter()
        for _ in range(steps):
            t0 = time.perf_counter()
            batch = sample()
            sample_s += time.perf_counter() - t0
            update(batch)
        seconds = time.perf_counter() - start
        proto.write(json.dumps({"steps": steps, "seconds": seconds, "sample_s": sample_s}) + "\n")


# ---- parent ----------------------------------------------------------------------------------
def start_worker(python: Path, side: str, algo: str, kind: str, data: Path, args, log) -> Worker:
    """A long-lived worker process of one side (``python`` runs this file with ``--worker``)."""
    command = [str(python), str(Path(__file__).resolve()), "--worker", side]
    command += ["--algo", algo, "--action", kind, "--data", str(data)]
    command += ["--threads", str(args.threads), "--seed", str(args.seed)]
    return Worker(command, side, args.threads, log)


def ensure_d3rlpy_venv(venv: Path) -> tuple[Path, float | None]:
    """The venv's python, after creating ``venv`` with d3rlpy when it lacks it; install seconds."""
    torch, *rest = D3RLPY_REQUIREMENTS
    return ensure_venv(
        venv, rest, "d3rlpy", D3RLPY_VERSION, torch, say=say, expect="about a minute"
    )


@dataclass
class CaseResult:
    algo: str
    kind: str
    ours: list[Timing]
    theirs: list[Timing]
    error: str | None = None


def bench_case(algo: str, kind: str, d3rlpy_python: Path | None, args, scratch: Path) -> CaseResult:
    """Build both sides at once, warm them up, then time them alternately."""
    data = scratch / f"{kind}.npz"
    if not data.exists():
        write_dataset(data, kind, args.seed)
    result = CaseResult(algo, kind, [], [])
    sides = [("ours", Path(sys.executable))]
    if d3rlpy_python and HAS_BASELINE[(algo, kind)]:
        sides.append(("d3rlpy", d3rlpy_python))
    workers: list[Worker] = []
    try:
        for side, python in sides:
            log = open(scratch / f"{algo}-{kind}-{side}.log", "w+")  # noqa: SIM115
            workers.append(start_worker(python, side, algo, kind, data, args, log))
        for worker in workers:
            worker.wait_ready()
            worker.run(args.warmup)
        for repeat in range(args.repeats):
            for worker in workers:
                timing = Timing(**worker.run(args.steps))
                (result.ours if worker.name == "ours" else result.theirs).append(timing)
                say(
                    f"{algo} {kind} {worker.name} {repeat + 1}/{args.repeats}: "
                    f"{timing.steps_per_s:.1f} steps/s"
                )
    except RuntimeError as exc:
        result.error = str(exc)
    finally:
        for worker in workers:
            worker.close()
            worker.log.close()
    return result


def _median(timings: list[Timing], rate: str) -> float | None:
    return median([getattr(t, rate) for t in timings])


HEADER = [
    "algorithm",
    "actions",
    "ours steps/s",
    "d3rlpy steps/s",
    "ratio",
    "target",
    "ours upd/s",
    "d3rlpy upd/s",
    "upd ratio",
]


def report(results: list[CaseResult]) -> list[str]:
    """Print the table and the verdicts; return the missed targets."""
    rows, missed = [HEADER], []
    for r in results:
        ours, theirs = _median(r.ours, "steps_per_s"), _median(r.theirs, "steps_per_s")
        ours_upd, theirs_upd = _median(r.ours, "updates_per_s"), _median(r.theirs, "updates_per_s")
        ratio = ours / theirs if ours and theirs else None
        upd_ratio = ours_upd / theirs_upd if ours_upd and theirs_upd else None
        name = f"{r.algo} {r.kind}"
        if r.error:
            missed.append(f"{name}: {r.error.splitlines()[0]}")
            verdict = "error"
        elif ratio is None:
            verdict = "n/a"
        elif ratio < MIN_RATIO:
            missed.append(f"{name}: ratio {ratio:.2f} < {MIN_RATIO}")
            verdict = "MISSED"
        else:
            verdict = "met"
        rows.append(
            [
                r.algo.upper(),
                r.kind,
                fmt(ours),
                fmt(theirs),
                fmt(ratio, ".2f"),
                f">= {MIN_RATIO} {verdict}",
                fmt(ours_upd),
                fmt(theirs_upd),
                fmt(upd_ratio, ".2f"),
            ]
        )
    widths = [max(len(row[c]) for row in rows) for c in range(len(HEADER))]
    for row in rows:
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)))
    print(
        "(medians over the repeats; a step = one batch sampled + one update. upd/s excludes the\n"
        " sampling time. ratio = ours / d3rlpy; d3rlpy has no discrete IQL.)"
    )
    print_targets(missed)
    return missed


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Gradient steps/s of our CQL/IQL/TD3+BC/BCQ vs d3rlpy 2.8.1 (256x256 MLPs, "
        "batch 256).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--steps", type=int, default=200, help="timed steps per repeat")
    parser.add_argument("--warmup", type=int, default=20, help="untimed steps before timing")
    parser.add_argument("--repeats", type=int, default=3, help="alternating rounds per case")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each side")
    parser.add_argument("--seed", type=int, default=0, help="seed of the data and both sides")
    parser.add_argument(
        "--quick", action="store_true", help="smoke run: 20 steps, 5 warm-up, 1 repeat"
    )
    parser.add_argument(
        "--d3rlpy-venv",
        type=Path,
        default=DEFAULT_VENV,
        help="venv with d3rlpy (created if missing)",
    )
    parser.add_argument(
        "--cases",
        nargs="+",
        choices=[f"{a}-{k}" for a, k in CASES],
        default=[f"{a}-{k}" for a, k in CASES],
        help="which algorithm-action cases to run",
    )
    # Internal: what a worker process of this script does.
    parser.add_argument("--worker", choices=("ours", "d3rlpy"), help=argparse.SUPPRESS)
    parser.add_argument("--algo", help=argparse.SUPPRESS)
    parser.add_argument("--action", help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.repeats = 20, 5, 1
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        serve(args)
        return 0
    try:
        d3rlpy_python, install_s = ensure_d3rlpy_venv(args.d3rlpy_venv)
        if install_s is not None:
            say(f"d3rlpy venv installed in {install_s:.0f} s")
    except (subprocess.CalledProcessError, OSError) as exc:
        say(f"could not set up d3rlpy in {args.d3rlpy_venv}: {exc}")
        d3rlpy_python = None
    print(
        f"steps/s, {args.steps} steps x {args.repeats} repeats, {args.threads} thread(s), "
        f"batch {BATCH_SIZE}, MLPs {'x'.join(map(str, HIDDEN))}, "
        f"{EPISODES * EPISODE_STEPS:,} transitions, obs dim {OBS_DIM}"
    )
    print(
        f"GEMM peak of this machine now, fp32 torch.mm, {args.threads} thread(s): "
        f"{gemm_peak(args.threads, size=256) / 1e9:.1f} GFLOP/s at 256² (the networks' width "
        f"and batch), {gemm_peak(args.threads) / 1e9:.1f} GFLOP/s at 1024²",
        flush=True,
    )
    results = []
    with tempfile.TemporaryDirectory(prefix="rlpipe-bench-offline-") as scratch:
        for case in args.cases:
            algo, kind = case.split("-")
            results.append(bench_case(algo, kind, d3rlpy_python, args, Path(scratch)))
    report(results)
    if d3rlpy_python is None:
        print(f"TARGET MISSED: no d3rlpy baseline (venv {args.d3rlpy_venv} could not be set up)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

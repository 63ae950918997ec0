"""OPE speed: a DR point estimate vs DR with a bootstrap interval, and FQE steps/s vs d3rlpy.

1. DR on ``--episodes`` synthetic episodes (default 100,000; lengths uniform in 1..20, 100
   states, 4 actions, softmax behaviour and target over fixed logit tables, so every ratio
   π/μ is exact, and a fixed random Q̂ table [S, A]). **point** times one DR estimate end to end
   from per-step arrays: ratios and Q̂(s, a), V̂(s) = Σ_a π(a|s) Q̂(s, a) from the tables,
   ``pad_episodes``, ``dr_estimate(...).value``. **interval** times the same plus a
   ``--resamples`` (1,000) bootstrap (``bootstrap_values``) and its BCa interval. A table
   lookup is the cheapest Q̂ there is, so the ratio is the least favourable one. Target:
   interval ≤ 10× point (medians of ``--repeats`` alternating runs).
2. FQE gradient steps/s at equal sizes (256×256 Q network, batch 256, 4 discrete actions, the
   100,000 synthetic transitions of ``bench/offline_speed.py``): ours is the body of
   ``evals.ope.fqe.fit_fqe``'s loop (sample rows + TD loss + Adam step + Polyak) for a fixed
   linear-softmax target policy; d3rlpy's is ``sample_transition_batch`` + ``DiscreteFQE.update``
   evaluating an untrained ``DQN`` (its greedy action is computed every step). Each side runs
   in its own worker process, d3rlpy in the venv ``bench/offline_speed.py`` creates, and they
   alternate for ``--repeats`` rounds. No target: the ratio is reported.

    .venv/bin/python bench/ope.py [--episodes 100000] [--resamples 1000] [--repeats 3]
                                  [--fqe-steps 200] [--threads 1] [--quick]

Always exits 0; a missed target prints a ``TARGET MISSED: ...`` line.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# Only the standard library at module level: the d3rlpy venv runs this same file as its worker.
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import offline_speed  # noqa: E402
from offline_speed import BATCH_SIZE, HIDDEN, N_ACTIONS, OBS_DIM, Timing  # noqa: E402
from peers import Worker, fmt, print_targets, sayer  # noqa: E402

say = sayer("ope")

MAX_RATIO = 10.0
MAX_HORIZON = 20
N_STATES = 100
GAMMA = 0.95
LEVEL = 0.95
LEARNING_RATE = 3e-4


# ---- DR point estimate vs interval -------------------------------------------------------------
def synthetic_steps(episodes: int, seed: int) -> dict[str, Any]:
    """Per-step arrays (episode, state, action, reward) of episodes logged by a softmax behaviour,
    with the behaviour's and the target's logit tables and a fixed Q̂ table, all [S, A]."""
    import numpy as np

    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, MAX_HORIZON + 1, episodes)
    steps = int(lengths.sum())
    behaviour_logits = rng.standard_normal((N_STATES, N_ACTIONS))
    target_logits = behaviour_logits + 0.5 * rng.standard_normal((N_STATES, N_ACTIONS))
    state = rng.integers(0, N_STATES, steps)
    cdf = np.cumsum(_softmax(behaviour_logits), axis=1)[state]
    action = (rng.random(steps)[:, None] > cdf[:, :-1]).sum(1)
    return {
        "episode": np.repeat(np.arange(episodes), lengths),
        "state": state,
        "action": action,
        "reward": rng.standard_normal(steps) + (action == 0),
        "behaviour_logits": behaviour_logits,
        "target_logits": target_logits,
        "q_table": rng.standard_normal((N_STATES, N_ACTIONS)),
    }


def _softmax(logits):
    import numpy as np

    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


def dr_point(data: dict[str, Any]):
    """ratios and Q̂/V̂ from the tables → ``pad_episodes`` → ``dr_estimate``; (Estimate, value)."""
    from evals.ope.episodes import pad_episodes
    from evals.ope.estimators import dr_estimate

    s, a = data["state"], data["action"]
    pi, mu = _softmax(data["target_logits"]), _softmax(data["behaviour_logits"])
    q = data["q_table"]
    ratio = pi[s, a] / mu[s, a]
    v_table = (pi * q).sum(axis=1)
    ep = pad_episodes(data["episode"], data["reward"], ratio, q[s, a], v_table[s])
    estimate = dr_estimate(ep, GAMMA)
    return estimate, estimate.value


def dr_interval(data: dict[str, Any], resamples: int, seed: int):
    """:func:`dr_point` plus a bootstrap BCa interval; (value, Interval)."""
    from evals.ope.intervals import bca_interval, bootstrap_values

    estimate, value = dr_point(data)
    return value, bca_interval(estimate, bootstrap_values(estimate, resamples, seed), LEVEL)


def _timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    result = fn()
    return time.perf_counter() - start, result


def bench_dr(args: argparse.Namespace) -> dict[str, Any]:
    """Median seconds of a point estimate and of point + interval, alternated ``repeats`` times."""
    data = synthetic_steps(args.episodes, args.seed)
    dr_interval(data, args.resamples, args.seed)
    point, interval = [], []
    for repeat in range(args.repeats):
        point.append(_timed(lambda: dr_point(data))[0])
        seconds, (value, ci) = _timed(lambda: dr_interval(data, args.resamples, args.seed))
        interval.append(seconds)
        say(
            f"dr {repeat + 1}/{args.repeats}: point {point[-1]:.3f} s, with CI {interval[-1]:.3f} s"
        )
    return {
        "episodes": args.episodes,
        "steps": len(data["episode"]),
        "point_s": statistics.median(point),
        "interval_s": statistics.median(interval),
        "value": value,
        "ci": (ci.low, ci.high),
    }


# ---- FQE workers -------------------------------------------------------------------------------
def _ours_fqe(arrays: dict[str, Any], seed: int) -> tuple[Callable, Callable]:
    """Rows sampled as ``fit_fqe`` does, and the rest of its loop body as one update."""
    import copy

    import numpy as np
    import torch

    from evals.ope.config import FQEConfig
    from evals.ope.fqe import _Tensors
    from models.offline.data import ActionSpace, Transitions
    from models.offline.networks import DiscreteQ
    from models.offline.replay import ObsNormaliser

    obs = arrays["observations"]
    last = np.flatnonzero(arrays["timeouts"])
    rows = np.setdiff1d(np.arange(len(obs)), last)
    data = Transitions(
        obs=obs[rows],
        action=arrays["actions"][rows],
        reward=arrays["rewards"][rows],
        next_obs=obs[rows + 1],
        terminated=np.zeros(len(rows), bool),
        truncated=np.isin(rows + 1, last),
        has_next_obs=np.ones(len(rows), bool),
        episode=np.searchsorted(last, rows),
        action_space=ActionSpace("discrete", n=N_ACTIONS),
    )
    policy = _SoftmaxPolicy(ObsNormaliser.fit(data.obs), seed)
    config = FQEConfig(
        gamma=GAMMA, hidden_sizes=HIDDEN, learning_rate=LEARNING_RATE, batch_size=BATCH_SIZE
    )
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    net = DiscreteQ(OBS_DIM, N_ACTIONS, tuple(HIDDEN))
    target = copy.deepcopy(net).requires_grad_(False)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    tensors = _Tensors(policy, data, policy.normaliser, config)

    def update(batch_rows: torch.Tensor) -> None:
        loss = tensors.td_error(net, target, batch_rows, config.gamma)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), config.tau)

    def sample() -> torch.Tensor:
        return torch.randint(len(tensors), (config.batch_size,), generator=generator)

    return sample, update


class _SoftmaxPolicy:
    """π(a|s) = softmax(normalised s · W), W fixed [D, A]: the target policy our FQE evaluates."""

    def __init__(self, normaliser, seed: int):
        import numpy as np

        self.normaliser = normaliser
        self.weights = np.random.default_rng(seed).standard_normal((OBS_DIM, N_ACTIONS))

    def action_probs(self, obs):
        return _softmax(self.normaliser(obs) @ self.weights)


def _d3rlpy_fqe(arrays: dict[str, Any], seed: int) -> tuple[Callable, Callable]:
    """``sample_transition_batch`` and ``DiscreteFQE.update`` evaluating an untrained DQN."""
    import d3rlpy

    d3rlpy.seed(seed)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"],
        timeouts=arrays["timeouts"],
        action_space=d3rlpy.constants.ActionSpace.DISCRETE,
        action_size=N_ACTIONS,
    )
    encoder = d3rlpy.models.VectorEncoderFactory(hidden_units=HIDDEN)
    policy = d3rlpy.algos.DQNConfig(batch_size=BATCH_SIZE, encoder_factory=encoder).create(
        device="cpu:0"
    )
    policy.build_with_dataset(dataset)
    config = d3rlpy.ope.FQEConfig(
        batch_size=BATCH_SIZE, encoder_factory=encoder, learning_rate=LEARNING_RATE, gamma=GAMMA
    )
    fqe = d3rlpy.ope.DiscreteFQE(algo=policy, config=config, device="cpu:0")
    fqe.build_with_dataset(dataset)
    return (lambda: dataset.sample_transition_batch(BATCH_SIZE)), fqe.update


def serve(args: argparse.Namespace) -> None:
    """Worker: build one FQE side, say ready, then time ``N`` steps per ``N`` read on stdin (the
    protocol of ``bench/offline_speed.py``'s workers)."""
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    build = _ours_fqe if args.worker == "ours" else _d3rlpy_fqe
    sample, update = build(dict(np.load(args.data)), args.seed)
    proto.write("ready\n")
    for line in sys.stdin:
        steps, sample_s = int(line), 0.0
        start = time.perf_counter()
        for _ in range(steps):
            t0 = time.perf_counter()
            batch = sample()
            sample_s += time.perf_counter() - t0
            update(batch)
        seconds = time.perf_counter() - start
        proto.write(json.dumps({"steps": steps, "seconds": seconds, "sample_s": sample_s}) + "\n")


def start_fqe_worker(python: Path, side: str, data: Path, args: argparse.Namespace, log) -> Worker:
    """An FQE worker: this file run with ``--worker`` by the side's python."""
    command = [str(python), str(Path(__file__).resolve()), "--worker", side]
    command += ["--data", str(data), "--threads", str(args.threads), "--seed", str(args.seed)]
    return Worker(command, side, args.threads, log)


def bench_fqe(args: argparse.Namespace, scratch: Path) -> dict[str, Any]:
    """Timings of both FQE sides, alternated ``repeats`` times; an error message if one failed."""
    data = scratch / "discrete.npz"
    offline_speed.write_dataset(data, "discrete", args.seed)
    sides = [("ours", Path(sys.executable))]
    try:
        d3rlpy_python, install_s = offline_speed.ensure_d3rlpy_venv(args.d3rlpy_venv)
        if install_s is not None:
            say(f"d3rlpy venv installed in {install_s:.0f} s")
        sides.append(("d3rlpy", d3rlpy_python))
        error = None
    except (subprocess.CalledProcessError, OSError) as exc:
        error = f"no d3rlpy baseline (venv {args.d3rlpy_venv} could not be set up: {exc})"
    timings: dict[str, list[Timing]] = {side: [] for side, _ in sides}
    workers: list[Worker] = []
    try:
        for side, python in sides:
            log = open(scratch / f"fqe-{side}.log", "w+")  # noqa: SIM115
            workers.append(start_fqe_worker(python, side, data, args, log))
        for worker in workers:
            worker.wait_ready()
            worker.run(args.warmup)
        for repeat in range(args.repeats):
            for worker in workers:
                timings[worker.name].append(Timing(**worker.run(args.fqe_steps)))
                rate = timings[worker.name][-1].steps_per_s
                say(f"fqe {worker.name} {repeat + 1}/{args.repeats}: {rate:.1f} steps/s")
    except RuntimeError as exc:
        error = str(exc)
    finally:
        for worker in workers:
            worker.close()
            worker.log.close()
    return {"ours": timings["ours"], "d3rlpy": timings.get("d3rlpy", []), "error": error}


# ---- report ------------------------------------------------------------------------------------
def _table(rows: list[list[str]]) -> None:
    widths = [max(len(row[c]) for row in rows) for c in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)))


def report(dr: dict[str, Any], fqe: dict[str, Any], args: argparse.Namespace) -> list[str]:
    """Print both tables; return the missed targets."""
    missed = []
    ratio = dr["interval_s"] / dr["point_s"]
    verdict = "met" if ratio <= MAX_RATIO else "MISSED"
    if ratio > MAX_RATIO:
        missed.append(f"DR interval costs {ratio:.1f}x the point estimate (target <= {MAX_RATIO})")
    print(
        f"DR point estimate vs point + {args.resamples}-resample bootstrap BCa {LEVEL:.0%} interval"
        f" (median of {args.repeats})"
    )
    _table(
        [
            ["episodes", "steps", "point s", "interval s", "ratio", "target", "DR", "interval"],
            [
                f"{dr['episodes']:,}",
                f"{dr['steps']:,}",
                f"{dr['point_s']:.3f}",
                f"{dr['interval_s']:.3f}",
                f"{ratio:.2f}",
                f"<= {MAX_RATIO:g} {verdict}",
                f"{dr['value']:.4f}",
                f"[{dr['ci'][0]:.4f}, {dr['ci'][1]:.4f}]",
            ],
        ]
    )
    print()
    print(
        f"FQE steps/s ({args.fqe_steps} steps x {args.repeats} repeats, {args.threads} thread(s),"
        f" batch {BATCH_SIZE}, Q {'x'.join(map(str, HIDDEN))}, {N_ACTIONS} actions)"
    )
    row = []
    for rate in ("steps_per_s", "updates_per_s"):
        ours, theirs = (offline_speed._median(fqe[side], rate) for side in ("ours", "d3rlpy"))
        ratio = ours / theirs if ours and theirs else None
        row += [
            fmt(ours),
            fmt(theirs),
            fmt(ratio, ".2f"),
        ]
    header = ["ours steps/s", "d3rlpy steps/s", "ratio", "ours upd/s", "d3rlpy upd/s", "upd ratio"]
    _table([header, row])
    print(
        "(a step = one batch sampled + one update; upd/s excludes the sampling. ratio = ours /\n"
        " d3rlpy. ours: π-weighted next value from precomputed π(a'|s'), Polyak target;\n"
        " d3rlpy: greedy next action of the evaluated DQN each step, hard target copy.)"
    )
    if fqe["error"]:
        missed.append(f"FQE: {fqe['error'].splitlines()[0]}")
    print_targets(missed)
    return missed


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="DR point estimate vs bootstrap interval time; FQE steps/s vs d3rlpy.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--episodes", type=int, default=100_000, help="synthetic DR episodes")
    parser.add_argument("--resamples", type=int, default=1000, help="bootstrap resamples")
    parser.add_argument("--repeats", type=int, default=3, help="alternating rounds of each part")
    parser.add_argument("--fqe-steps", type=int, default=200, help="timed FQE steps per repeat")
    parser.add_argument("--warmup", type=int, default=20, help="untimed FQE steps before timing")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each FQE side")
    parser.add_argument("--seed", type=int, default=0, help="seed of the data and both sides")
    parser.add_argument(
        "--quick", action="store_true", help="smoke run: 20 FQE steps, 5 warm-up, 1 repeat"
    )
    parser.add_argument(
        "--d3rlpy-venv",
        type=Path,
        default=offline_speed.DEFAULT_VENV,
        help="venv with d3rlpy (created if missing)",
    )
    # Internal: what a worker process of this script does.
    parser.add_argument("--worker", choices=("ours", "d3rlpy"), help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quick:
        args.fqe_steps, args.warmup, args.repeats = 20, 5, 1
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        serve(args)
        return 0
    dr = bench_dr(args)
    with tempfile.TemporaryDirectory(prefix="rlpipe-bench-ope-") as scratch:
        fqe = bench_fqe(args, Path(scratch))
    report(dr, fqe, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

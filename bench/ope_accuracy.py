"""OPE accuracy against the simulator's exact truth: errors, interval coverage and ranking.

Simulated coding-assistant logs (the mixture of the logged checkpoints) are simulated and
ingested through the real stages into a kept store (``--cache``). Targets: BC, CQL and IQL
trained on the train split (``models.offline.train.fit``, the overrides of
``bench/offline_quality.py``), every logged checkpoint and a uniform-random policy. FQE
(validation for early stopping) and MDR's state-ratio model are fitted once per target on the
train split, and every estimator of ``evals.ope`` is compared with
``CodingAssistantWorld.true_value``:

1. accuracy: |V̂ − V|/|V| of DM (FQE), IS, WIS, PDIS, DR, WDR, DR_TUNED and MDR on the logs'
   held-out episodes (validation and test splits, the models cross-fitted as the ope stage does)
   and on a larger draw of fresh sessions of the same logging mixture;
2. calibration: over ``--seeds`` fresh evaluation draws of held-out size (FQE, the targets and
   the truncation thresholds held fixed), how often DR's 95% bootstrap intervals (normal with the
   bootstrap SE — the ope stage's default — percentile and BCa) cover the truth and
   how often the 95% empirical-Bernstein and truncated (Thomas et al. 2015) lower bounds fall
   below it; and MDR's bias, sd, RMSE and normal-interval coverage;
3. ranking: Spearman correlation of DR (DR_TUNED, MDR) estimates with the true values, and
   regret@1;
4. with ``--refit DRAWS`` instead, end-to-end calibration: the ope stage's own evaluation on
   DRAWS fresh logs with FQE and the state ratios refitted on each, reporting per estimator
   and target bias, RMSE, the share of records marked reliable and the coverage of the
   interval each record carries.

    .venv/bin/python bench/ope_accuracy.py            # 10k sessions, 100 seeds
    .venv/bin/python bench/ope_accuracy.py --quick    # 3k sessions, 20 seeds, small budgets
    .venv/bin/python bench/ope_accuracy.py --quick --refit 50   # end-to-end: models refitted

Always exits 0; a missed target prints ``TARGET MISSED: ...``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SHOWN = ("dm", "is", "wis", "pdis", "dr", "wdr", "dr_tuned", "mdr")
ERROR_TARGETS = {"dr": 0.05, "wdr": 0.05, "mdr": 0.05, "dm": 0.10}
COVERAGE_RANGE = (0.90, 0.99)
LOWER_BOUND_TARGET = 0.95
LEVEL = 0.95
LATENCY_CAP_S = 5.0  # stated bound on a shown suggestion's latency (medians sum to < 0.6 s)


@dataclass(frozen=True)
class Budget:
    sessions: int  # logged sessions simulated and ingested
    policy_steps: int  # gradient steps of BC/CQL/IQL
    fqe_steps: int
    fresh_sessions: int  # held-out accuracy draw
    scale_sessions: int  # a larger fresh draw, where the on-policy floor is below the targets
    seeds: int  # calibration draws
    resamples: int  # bootstrap resamples


FULL = Budget(10_000, 5000, 4000, 10_000, 200_000, 100, 1000)
QUICK = Budget(3000, 1000, 1000, 3000, 20_000, 20, 200)


@dataclass(frozen=True)
class WithNormaliser:
    """A discrete policy plus the observation normaliser FQE reads from ``policy.normaliser``."""

    policy: Any
    normaliser: Any

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        return self.policy.action_probs(obs)


class UniformPolicy:
    """π(a|s) = 1/K."""

    def __init__(self, n_actions: int) -> None:
        self.n_actions = n_actions

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        return np.full((len(obs), self.n_actions), 1.0 / self.n_actions)


# ---- data ------------------------------------------------------------------------------------
def logged_splits(cache: Path, sessions: int):
    """Simulate + ingest through the pipeline stages: (train, validation, all splits, held-out
    row mask of the latter (validation and test), world)."""
    from bench.offline_quality import simulated_logs
    from pipeline.simulate.generate import world_from_manifest
    from pipeline.transitions import load_transitions

    root, manifest, sim = simulated_logs(cache, sessions)
    from pipeline.stages.ope import EVALUATION_SPLITS

    train = load_transitions(root, "train", manifest["action_space"])
    validation = load_transitions(root, "validation", train.action_space)
    data = load_transitions(root, ("train", *EVALUATION_SPLITS), train.action_space)
    held_out = np.isin(data.info["split"], EVALUATION_SPLITS)
    return train, validation, data, held_out, world_from_manifest(sim)


def fresh_sessions(world, n: int, rng: np.random.Generator):
    """``n`` new sessions of the logging mixture (each under a uniformly drawn checkpoint, as the
    logs' equal-length deployment windows give), rolled out by ``world.roll_out`` with the
    world's own samplers and never cut off, as :class:`Transitions`."""
    from models.offline.data import ActionSpace, Transitions

    users, tasks = world.sample_initial(n, rng)
    checkpoint = rng.integers(len(world.checkpoints), size=n)

    def behaviour(idx: np.ndarray, obs: np.ndarray) -> np.ndarray:
        probs = np.empty((len(idx), len(world.checkpoints[0].bias) + 1))
        for c, policy in enumerate(world.checkpoints):
            sel = checkpoint[idx] == c
            if sel.any():
                probs[sel] = policy.action_probs(obs[sel])
        return probs

    cols: dict[str, list[np.ndarray]] = {
        k: [] for k in ("session", "step", "obs", "action", "probs", "reward", "terminal")
    }
    for step in world.roll_out(users, tasks, behaviour, rng):
        for name, value in (
            ("session", step.sessions),
            ("step", np.full(len(step.sessions), step.t)),
            ("obs", step.obs),
            ("action", step.actions),
            ("probs", step.probs),
            ("reward", step.draw.reward),
            ("terminal", step.terminal),
        ):
            cols[name].append(value)
    flat = {k: np.concatenate(v) for k, v in cols.items()}
    order = np.lexsort((flat["step"], flat["session"]))
    flat = {k: v[order] for k, v in flat.items()}
    rows = len(order)
    same_next = np.r_[flat["session"][1:] == flat["session"][:-1], False]
    next_obs = np.zeros_like(flat["obs"])
    next_obs[:-1][same_next[:-1]] = flat["obs"][1:][same_next[:-1]]
    action = flat["action"].astype(np.int64)
    names = np.array(world.checkpoint_names, dtype=object)
    return Transitions(
        obs=flat["obs"],
        action=action,
        reward=flat["reward"].astype(np.float32),
        next_obs=next_obs,
        terminated=flat["terminal"].astype(bool),
        truncated=np.zeros(rows, bool),
        has_next_obs=same_next,
        episode=flat["session"].astype(np.int64),
        action_space=ActionSpace("discrete", n=flat["probs"].shape[1]),
        propensity=flat["probs"][np.arange(rows), action],
        action_probs=flat["probs"],
        info={"checkpoint": names[checkpoint[flat["session"]]]},
    )


# ---- targets and estimates -------------------------------------------------------------------
def candidate_policies(train, world, steps: int) -> dict[str, Any]:
    """BC, CQL, IQL (trained on ``train``), the logged checkpoints and a uniform policy."""
    import torch

    from bench.offline_quality import algorithm_config
    from models.offline.config import LoopConfig
    from models.offline.replay import ObsNormaliser
    from models.offline.train import fit

    torch.set_num_threads(1)
    policies: dict[str, Any] = {}
    for algo in ("bc", "cql", "iql"):
        loop = LoopConfig(steps=steps, log_every=250, checkpoint_every=250, seed=0)
        start = time.perf_counter()
        policies[algo] = fit(algo, train, algorithm_config("sim", algo), loop).policy
        print(f"trained {algo} ({time.perf_counter() - start:.0f}s)", flush=True)
    normaliser = ObsNormaliser.fit(train.obs)
    for ckpt in world.checkpoints:
        policies[ckpt.name] = WithNormaliser(ckpt, normaliser)
    policies["uniform"] = WithNormaliser(UniformPolicy(train.action_space.n), normaliser)
    return policies


def fit_models(policy, train, validation, config):
    """FQE (validation for early stopping) and the state-ratio model, both on ``train``."""
    from evals.ope.evaluate import step_ratios
    from evals.ope.fqe import fit_fqe
    from evals.ope.marginal import fit_state_ratio

    fqe = fit_fqe(policy, train, validation, config.fqe)
    ratio = step_ratios(policy, train)[0]
    state_ratio = fit_state_ratio(
        train.obs,
        train.info["checkpoint"],
        train.episode,
        ratio,
        policy.normaliser,
        config.state_ratio,
    )
    return fqe, state_ratio


def estimates_on(target, models, data, config):
    """Every estimator of ``evals.ope`` on ``data`` with fixed (FQE, state-ratio) models:
    (estimates, episodes)."""
    from evals.ope.episodes import pad_episodes
    from evals.ope.evaluate import all_estimates, model_values, step_ratios
    from evals.ope.marginal import step_positions

    fqe, state_ratio = models
    ratio, pi, _, _ = step_ratios(target, data)
    values = model_values(fqe, target, data, pi, config.fqe.next_action_samples, config.seed)
    w_hat = state_ratio(data.obs, data.info["checkpoint"], step_positions(data.episode))
    ep = pad_episodes(data.episode, data.reward, ratio, *values, w_hat)
    return all_estimates(ep, config.fqe.gamma), ep


def cross_fitted_estimates_on(target, data, evaluate, config):
    """As the ope stage does: FQE and the state ratios cross-fitted over ``config.folds`` folds
    of the held-out rows (each fold's models fitted on train and the other folds), every
    estimator on the held-out rows."""
    from evals.ope.episodes import pad_episodes
    from evals.ope.evaluate import all_estimates, cross_fitted_values

    cf = cross_fitted_values(target, data, evaluate, config)
    held_out = data.subset(evaluate)
    ep = pad_episodes(
        held_out.episode,
        held_out.reward,
        cf.ratios[0],
        cf.q_hat,
        cf.v_hat,
        cf.continuation,
        cf.state_ratio,
    )
    return all_estimates(ep, config.fqe.gamma), ep


REFIT_TARGETS = ("bc", "cql", "iql", "assist-v3")
REFIT_EVALUATED = 0.2  # share of each draw's episodes evaluated, as validation + test splits


def refit_draw(world, sessions: int, draw: int):
    """One fresh log of ``sessions`` sessions (a new user's data) and its evaluated-row mask:
    the hashed fifth of the episodes the ope stage would hold out."""
    from evals.ope.evaluate import unit_hash

    data = fresh_sessions(world, sessions, np.random.default_rng([world.config.seed, 5000, draw]))
    ids = np.array([f"draw{draw}-{e}" for e in data.episode], dtype=object)
    data.info["episode_id"] = ids
    return data, unit_hash(ids, "refit-evaluated") < REFIT_EVALUATED


def end_to_end_calibration(
    policies,
    truth,
    world,
    draws: int,
    sessions: int,
    config,
    log: Path | None = None,
    start: int = 0,
) -> list:
    """The ope stage's estimator as a user runs it, on ``draws`` fresh logs: FQE and the state
    ratios refitted and cross-fitted on each (``evaluate_targets``, the stage's own code), then
    per estimator and target the bias, RMSE, the share of records marked reliable and the
    coverage of the interval each record carries (all records, and the reliable ones). The
    table is printed after 10 and 25 draws too, so a long run reports as it goes. Returns the
    lines of targets missed: coverage outside 90–99% for records that claim a confidence
    interval (reliable). With ``log``, every draw's records and diagnostics are appended to it
    as JSON lines (to choose the ``[ope.trust]`` thresholds by these numbers); ``start`` is the
    first draw's index, so a later run adds new fresh logs to the same log file."""
    import json

    from evals.ope.evaluate import ESTIMATORS
    from pipeline.stages.ope import evaluate_targets

    targets = {name: (policies[name], name) for name in REFIT_TARGETS}
    methods = ESTIMATORS + (("model_based",) if config.model_based.enabled else ())
    rows: dict[str, dict[str, list]] = {n: {m: [] for m in methods} for n in targets}
    began = time.perf_counter()
    missed: list[str] = []
    for done, draw in enumerate(range(start, start + draws), start=1):
        data, evaluated = refit_draw(world, sessions, draw)
        for name, result in zip(
            targets, evaluate_targets(targets, data, evaluated, config), strict=True
        ):
            for m in methods:
                e = result.estimates[m]
                rows[name][m].append((e["value"], e["ci_low"], e["ci_high"], e["reliable"]))
            if log is not None:
                line = {"draw": draw, "target": name, "truth": truth[name]}
                line |= {"estimates": result.estimates, "diagnostics": result.diagnostics}
                with open(log, "a") as fh:
                    fh.write(json.dumps(line, default=float) + "\n")
        print(f"draw {done}/{draws} ({time.perf_counter() - began:.0f}s)", flush=True)
        if done in (10, 25) or done == draws:
            missed = calibration_table(rows, truth, done, sessions, config)
    return missed


def current_tuned_interval(tuned: dict, dr_value: float, level: float) -> tuple[float, float]:
    """Tuned DR's normal interval by today's rule from a logged record (its own bootstrap SE and
    DR's point), so draws logged under an earlier rule are scored the same way."""
    from scipy.stats import norm

    from evals.ope.intervals import Interval, tuned_dr_interval

    half = norm.ppf(0.5 + level / 2.0) * tuned["bootstrap_se"]
    own = Interval(tuned["value"] - half, tuned["value"] + half, level, "bootstrap_normal")
    ci = tuned_dr_interval(tuned["value"], own, dr_value)
    return ci.low, ci.high


def summarise_refit_log(log: Path, sessions: int, config) -> list[str]:
    """The end-to-end table of every draw in ``log`` (several runs appended), each record's
    reliability recomputed from its diagnostics under ``config.trust``; the missed targets."""
    import json

    from evals.ope.diagnostics import reliability
    from evals.ope.evaluate import ESTIMATORS

    rows: dict[str, dict[str, list]] = {}
    truth: dict[str, float] = {}
    draws: set[int] = set()
    for line in log.read_text().splitlines():
        r = json.loads(line)
        draws.add(r["draw"])
        truth[r["target"]] = r["truth"]
        per = rows.setdefault(r["target"], {m: [] for m in ESTIMATORS})
        for m in ESTIMATORS:
            e = r["estimates"][m]
            ok = reliability(m, r["diagnostics"], config.trust)[0]
            low, high = e["ci_low"], e["ci_high"]
            if m == "dr_tuned" and e["interval"] == "bootstrap_normal":
                low, high = current_tuned_interval(e, r["estimates"]["dr"]["value"], config.level)
            per[m].append((e["value"], low, high, ok))
    missed = calibration_table(rows, truth, len(draws), sessions, config)
    for m in ESTIMATORS:
        hits = [(lo <= truth[t] <= hi, ok) for t, per in rows.items() for _, lo, hi, ok in per[m]]
        covered = np.array([h for h, _ in hits])
        reliable = np.array([ok for _, ok in hits])
        share = (
            f"{100 * covered[reliable].mean():.0f}% of {reliable.sum()}" if reliable.any() else "-"
        )
        print(
            f"  {m:<9} all records {100 * covered.mean():.0f}% of {len(covered)}; reliable {share}"
        )
    return missed


def calibration_table(rows, truth, draws: int, sessions: int, config) -> list[str]:
    """Print the end-to-end table of ``rows`` (target → estimator → per-draw (value, ci_low,
    ci_high, reliable)); return the missed targets."""
    print(
        f"\nend-to-end calibration over {draws} fresh logs of {sessions} sessions "
        f"({REFIT_EVALUATED:.0%} of the episodes evaluated): FQE and state ratios refitted and "
        f"cross-fitted on each draw, stage defaults; {config.level:.0%} {config.interval} "
        "intervals as the records carry them"
    )
    print(
        f"{'target':<11}{'estimator':<10}{'truth':>8}{'bias':>8}{'rmse':>8}{'reliable':>9}"
        f"{'covered':>9}{'covered|reliable':>18}",
        flush=True,
    )
    missed = []
    for name, per in rows.items():
        v = truth[name]
        for m, values in per.items():
            a = np.array([r[:3] for r in values], dtype=float)
            ok = np.array([r[3] for r in values], dtype=bool)
            hit = (a[:, 1] <= v) & (v <= a[:, 2])
            cov_ok = float(hit[ok].mean()) if ok.any() else float("nan")
            print(
                f"{name:<11}{m:<10}{v:>8.3f}{a[:, 0].mean() - v:>+8.3f}"
                f"{np.sqrt(np.mean((a[:, 0] - v) ** 2)):>8.3f}{100 * ok.mean():>8.0f}%"
                f"{100 * hit.mean():>8.0f}%"
                + (f"{100 * cov_ok:>17.0f}%" if ok.any() else f"{'-':>18}"),
                flush=True,
            )
            if ok.sum() >= 10 and not COVERAGE_RANGE[0] <= cov_ok <= COVERAGE_RANGE[1]:
                missed.append(
                    f"end-to-end: {name} {m.upper()} coverage {100 * cov_ok:.0f}% of its "
                    f"{ok.sum()} reliable records outside "
                    f"[{100 * COVERAGE_RANGE[0]:.0f}%, {100 * COVERAGE_RANGE[1]:.0f}%]"
                )
    return missed


def return_bounds(world) -> tuple[float, float]:
    """A stated range [G_lo, G_hi] of discounted session returns: per-step rewards lie in
    [−τ + Σ negative weights − λ_latency·cap, max(0, −τ + Σ positive weights)]."""
    spec = world.reward_spec
    weights = spec.weights.model_dump()
    latency = weights.pop("latency_s")
    r_lo = -spec.tau + sum(min(w, 0.0) for w in weights.values()) - abs(latency) * LATENCY_CAP_S
    r_hi = max(0.0, -spec.tau + sum(max(w, 0.0) for w in weights.values()))
    g = world.config.gamma
    discount_sum = (1.0 - g**world.horizon) / (1.0 - g)
    return r_lo * discount_sum, r_hi * discount_sum


def max_trajectory_weight(world) -> float:
    """A priori bound on Π_t π/μ: each softmax checkpoint's scores span at most ``scale``, so
    μ(a|s) ≥ 1/(1 + (K − 1)·e^{scale/T}) for every action, and π ≤ 1."""
    k = len(world.checkpoints[0].bias) + 1
    mu_min = min(
        1.0 / (1.0 + (k - 1) * math.exp(c.scale / c.temperature)) for c in world.checkpoints
    )
    return mu_min ** (-world.horizon)


def shifted_is_values(ep, gamma: float, g_lo: float) -> np.ndarray:
    """X_i = w_{T_i}·(G_i − G_lo) ≥ 0 with E[X] = V − G_lo (trajectory IS of shifted returns)."""
    from evals.ope.estimators import returns

    return ep.cumulative_weights()[:, -1] * (returns(ep, gamma) - g_lo)


# ---- report ----------------------------------------------------------------------------------
def relative_error(value: float, truth: float) -> float:
    return abs(value - truth) / abs(truth)


def accuracy_table(
    title: str,
    rows: dict[str, dict[str, Any]],
    truth: dict[str, float],
    floor: dict[str, float],
):
    """Estimates with relative errors; ``floor`` is the 95% relative error of an on-policy
    Monte Carlo mean over as many sessions (running the target itself): no off-policy estimate
    on that many sessions can be expected to do better."""
    print(f"\n{title}")
    print(
        f"{'target':<10}{'truth':>8}"
        + "".join(f"{m.upper():>17}" for m in SHOWN)
        + f"{'ESS':>13}{'FQE TD':>8}{'MC floor':>10}"
    )
    for name, r in rows.items():
        cells = "".join(
            f"{r['est'][m]:>9.3f} ({100 * relative_error(r['est'][m], truth[name]):4.1f}%)"
            for m in SHOWN
        )
        print(
            f"{name:<10}{truth[name]:>8.3f}{cells}{r['ess']:>8.0f}/{r['n']:<5}{r['td']:>7.4f}"
            f"{100 * floor[name]:>9.1f}%"
        )


def ranking(estimated: dict[str, float], truth: dict[str, float]) -> tuple[float, str, float]:
    """Spearman ρ of estimates with true values, the estimated best, and regret@1."""
    from scipy.stats import spearmanr

    names = list(truth)
    rho = float(spearmanr([estimated[n] for n in names], [truth[n] for n in names]).statistic)
    picked = max(names, key=lambda n: estimated[n])
    return rho, picked, max(truth.values()) - truth[picked]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="3k sessions, 20 seeds, small budgets")
    parser.add_argument("--seeds", type=int, default=None, help="calibration draws")
    parser.add_argument(
        "--cache", default="/tmp/rlpipe-bench-offline-quality", help="simulator artifact store"
    )
    parser.add_argument(
        "--refit",
        type=int,
        default=0,
        metavar="DRAWS",
        help="only the end-to-end calibration: DRAWS fresh logs, every nuisance model refitted",
    )
    parser.add_argument(
        "--refit-sessions", type=int, default=1000, help="sessions per end-to-end draw"
    )
    parser.add_argument(
        "--refit-log", default=None, help="append each end-to-end draw's records here (JSONL)"
    )
    parser.add_argument(
        "--refit-start", type=int, default=0, help="index of the first end-to-end draw"
    )
    parser.add_argument(
        "--model-based",
        action="store_true",
        help="with --refit: also model-based OPE ([ope.model_based] enabled, its defaults)",
    )
    parser.add_argument(
        "--refit-summary",
        default=None,
        metavar="LOG",
        help="only print the end-to-end table of every draw in LOG (--refit-log files)",
    )
    args = parser.parse_args()
    if args.refit_summary:
        from evals.ope.config import OPEConfig

        missed = summarise_refit_log(Path(args.refit_summary), args.refit_sessions, OPEConfig())
        for line in missed:
            print(f"TARGET MISSED: {line}")
        return
    budget = QUICK if args.quick else FULL
    seeds = args.seeds or budget.seeds

    import torch

    from evals.ope.config import FQEConfig, ModelBasedConfig, OPEConfig
    from evals.ope.intervals import (
        bca_interval,
        best_truncation,
        bootstrap_values,
        empirical_bernstein_lower_bound,
        normal_interval,
        percentile_interval,
        truncated_lower_bound,
        tuned_dr_interval,
    )
    from pipeline.config import PIPELINE_GAMMA

    torch.set_num_threads(1)
    start = time.perf_counter()
    train, validation, logs, held_out, world = logged_splits(Path(args.cache), budget.sessions)
    n_held_out = logs.subset(held_out).n_episodes
    print(
        f"logs: {budget.sessions} sessions; train {train.n_episodes} / held-out (validation + "
        f"test) {n_held_out} episodes ({logs.truncated[held_out].sum()} held-out episodes cut off "
        "by the log window)",
        flush=True,
    )
    policies = candidate_policies(train, world, budget.policy_steps)
    truth = dict(zip(policies, world.true_values(list(policies.values())), strict=True))
    fqe_config = FQEConfig(
        gamma=PIPELINE_GAMMA,
        steps=budget.fqe_steps,
        min_steps=min(FQEConfig().min_steps, budget.fqe_steps // 2),
    )
    config = OPEConfig(resamples=budget.resamples, fqe=fqe_config)
    if args.refit:
        log = Path(args.refit_log) if args.refit_log else None
        missed = end_to_end_calibration(
            policies,
            truth,
            world,
            args.refit,
            args.refit_sessions,
            OPEConfig(model_based=ModelBasedConfig(enabled=args.model_based)),
            log,
            args.refit_start,
        )
        print(f"total {time.perf_counter() - start:.0f}s")
        for line in missed:
            print(f"TARGET MISSED: {line}")
        if not missed:
            print("all targets met")
        return
    models = {}
    for name, policy in policies.items():
        t0 = time.perf_counter()
        models[name] = fit_models(policy, train, validation, config)
        fqe = models[name][0]
        print(
            f"FQE + state ratio {name}: {fqe.steps} FQE steps, validation TD "
            f"{fqe.validation_td_error:.4f} ({time.perf_counter() - t0:.0f}s)",
            flush=True,
        )

    evaluations = {
        "held-out": None,
        "fresh": (budget.fresh_sessions, 901),
        "at scale": (budget.scale_sessions, 903),
    }
    acc: dict[str, dict[str, dict[str, Any]]] = {k: {} for k in evaluations}
    for split, draw in evaluations.items():
        data = None
        if draw is not None:
            data = fresh_sessions(
                world, draw[0], np.random.default_rng([world.config.seed, draw[1]])
            )
        for name, policy in policies.items():
            if data is None:
                est, ep = cross_fitted_estimates_on(policy, logs, held_out, config)
            else:
                est, ep = estimates_on(policy, models[name], data, config)
            w = ep.cumulative_weights()[:, -1]
            acc[split][name] = {
                "est": {m: est[m].value for m in SHOWN},
                "ess": float(w.sum() ** 2 / (w**2).sum()),
                "n": ep.n,
                "td": models[name][0].validation_td_error,
            }
        del data
    checked = [n for n in policies if n not in ("bc", "uniform")]
    missed: list[str] = []
    titles = {
        "held-out": f"accuracy on the logs' held-out episodes ({n_held_out}, FQE cross-fitted over "
        f"{config.folds} folds, as the ope stage does): estimate (relative error)",
        "fresh": f"accuracy on {budget.fresh_sessions} fresh held-out sessions of the logging "
        "mixture (not cut off): estimate (relative error)",
        "at scale": f"accuracy on {budget.scale_sessions} fresh sessions (the same models): "
        "where the MC floor is below the 5% target, so that it can be met",
    }
    floors = {
        split: {
            name: 1.96
            * world.monte_carlo_value(policy, acc[split][name]["n"], seed=11)[1]
            / abs(truth[name])
            for name, policy in policies.items()
        }
        for split in evaluations
    }
    for split in evaluations:
        accuracy_table(titles[split], acc[split], truth, floors[split])
        for name in checked:
            for method, limit in ERROR_TARGETS.items():
                err = relative_error(acc[split][name]["est"][method], truth[name])
                if err > limit:
                    missed.append(
                        f"{split}: {name} {method.upper()} relative error {100 * err:.1f}% > "
                        f"{100 * limit:.0f}% (on-policy Monte Carlo floor "
                        f"{100 * floors[split][name]:.1f}%)"
                    )

    g_lo, g_hi = return_bounds(world)
    w_max = max_trajectory_weight(world)
    threshold_data = fresh_sessions(
        world, n_held_out, np.random.default_rng([world.config.seed, 902])
    )
    thresholds = {}
    for name, policy in policies.items():
        _, ep = estimates_on(policy, models[name], threshold_data, config)
        x = shifted_is_values(ep, PIPELINE_GAMMA, g_lo)
        thresholds[name] = best_truncation(x, 1.0 - LEVEL, n_held_out)
    methods = ("normal", "percentile", "bca")
    calib = {
        name: {
            k: []
            for k in (
                "dr",
                "eb",
                "trunc",
                "tuned",
                "tuned_l",
                "tuned_h",
                "mdr",
                "mdr_l",
                "mdr_h",
                *(f"{m}_{e}" for m in methods for e in "lh"),
            )
        }
        for name in policies
    }
    for seed in range(seeds):
        data = fresh_sessions(
            world, n_held_out, np.random.default_rng([world.config.seed, 1000, seed])
        )
        for name, policy in policies.items():
            est, ep = estimates_on(policy, models[name], data, config)
            boot = bootstrap_values(est["dr"], budget.resamples, seed=seed)
            intervals = {
                "normal": normal_interval(est["dr"], boot, LEVEL),
                "percentile": percentile_interval(boot, LEVEL),
                "bca": bca_interval(est["dr"], boot, LEVEL),
            }
            x = shifted_is_values(ep, PIPELINE_GAMMA, g_lo)
            c = calib[name]
            c["dr"].append(est["dr"].value)
            tuned = est["dr_tuned"]
            tuned_ci = tuned_dr_interval(
                tuned.value,
                normal_interval(tuned, bootstrap_values(tuned, budget.resamples, seed), LEVEL),
                est["dr"].value,
            )
            c["tuned"].append(tuned.value)
            c["tuned_l"].append(tuned_ci.low)
            c["tuned_h"].append(tuned_ci.high)
            mdr = est["mdr"]
            mdr_ci = normal_interval(mdr, bootstrap_values(mdr, budget.resamples, seed), LEVEL)
            c["mdr"].append(mdr.value)
            c["mdr_l"].append(mdr_ci.low)
            c["mdr_h"].append(mdr_ci.high)
            for method, ci in intervals.items():
                c[f"{method}_l"].append(ci.low)
                c[f"{method}_h"].append(ci.high)
            c["eb"].append(
                g_lo + empirical_bernstein_lower_bound(x, 1.0 - LEVEL, 0.0, w_max * (g_hi - g_lo))
            )
            c["trunc"].append(g_lo + truncated_lower_bound(x, 1.0 - LEVEL, thresholds[name]))
    print(
        f"\ncalibration over {seeds} seeds: each seed draws {n_held_out} fresh sessions of the "
        "logging mixture (held-out size); FQE, the targets and the truncation thresholds c are "
        "fixed.\n"
        f"Lower bounds at δ = {1 - LEVEL:.2f} on X = w·(G − G_lo), stated range G ∈ "
        f"[{g_lo:.2f}, {g_hi:.2f}] (latency ≤ {LATENCY_CAP_S:.0f} s); empirical Bernstein with "
        f"X ≤ w_max·(G_hi − G_lo), w_max = {w_max:.3g} (a priori); truncated at c chosen on a "
        "separate fresh draw."
    )
    print(
        f"DR's 95% intervals: 'covered' is the share of seeds whose interval holds the truth "
        f"(normal = DR ± 1.96·bootstrap SE, the ope stage's default '{config.interval}' is "
        "checked), 'width' the mean width. DR_TUNED: RMSE over the seeds and the coverage of "
        "its interval as the ope stage reports it (centred on its point, covering its own "
        "normal interval and DR's). MDR: bias, sd and RMSE over the seeds and the coverage of "
        "its normal interval (its state-ratio model fixed, as FQE is)."
    )
    print(
        f"{'target':<10}{'truth':>8}{'DR mean':>9}{'DR sd':>8}"
        + "".join(f"{m + ' covered':>19}" for m in methods)
        + f"{'width':>8}{'EB below':>9}{'EB mean':>11}{'trunc below':>12}{'trunc mean':>11}"
        f"{'c':>9}{'DR_TUNED rmse':>15}{'normal covered':>16}"
        f"{'MDR bias':>10}{'MDR sd':>8}{'MDR rmse':>10}{'normal covered':>16}"
    )
    for name, c in calib.items():
        v = truth[name]
        dr = np.array(c["dr"])
        eb, trunc = np.array(c["eb"]), np.array(c["trunc"])
        covered = {
            m: float(((np.array(c[f"{m}_l"]) <= v) & (v <= np.array(c[f"{m}_h"]))).mean())
            for m in methods
        }
        width = np.mean(np.array(c[f"{config.interval}_h"]) - np.array(c[f"{config.interval}_l"]))
        eb_below, trunc_below = float((eb <= v).mean()), float((trunc <= v).mean())
        tuned_rmse = float(np.sqrt(np.mean((np.array(c["tuned"]) - v) ** 2)))
        tuned_cover = float(((np.array(c["tuned_l"]) <= v) & (v <= np.array(c["tuned_h"]))).mean())
        mdr = np.array(c["mdr"])
        mdr_cover = float(((np.array(c["mdr_l"]) <= v) & (v <= np.array(c["mdr_h"]))).mean())
        print(
            f"{name:<10}{v:>8.3f}{dr.mean():>9.3f}{dr.std(ddof=1):>8.3f}"
            + "".join(f"{100 * covered[m]:>18.0f}%" for m in methods)
            + f"{width:>8.3f}{100 * eb_below:>8.0f}%"
            f"{eb.mean():>11.3g}{100 * trunc_below:>11.0f}%{trunc.mean():>11.3f}"
            f"{thresholds[name]:>9.3g}{tuned_rmse:>15.3f}{100 * tuned_cover:>15.0f}%"
            f"{mdr.mean() - v:>+10.3f}{mdr.std(ddof=1):>8.3f}"
            f"{np.sqrt(np.mean((mdr - v) ** 2)):>10.3f}{100 * mdr_cover:>15.0f}%"
        )
        chosen = covered[config.interval]
        if not COVERAGE_RANGE[0] <= chosen <= COVERAGE_RANGE[1]:
            missed.append(
                f"calibration: {name} DR 95% {config.interval} interval coverage "
                f"{100 * chosen:.0f}% outside "
                f"[{100 * COVERAGE_RANGE[0]:.0f}%, {100 * COVERAGE_RANGE[1]:.0f}%]"
            )
        for label, below in (("empirical-Bernstein", eb_below), ("truncated", trunc_below)):
            if below < LOWER_BOUND_TARGET:
                missed.append(
                    f"calibration: {name} {label} lower bound below the truth "
                    f"{100 * below:.0f}% < {100 * LOWER_BOUND_TARGET:.0f}%"
                )

    print(f"\nranking of {len(policies)} candidates: {', '.join(policies)}")
    print(f"{'evaluation data':<40}{'Spearman':>9}{'picked':>10}{'regret@1':>10}")
    for split in evaluations:
        for method in ("dr", "dr_tuned", "mdr"):
            estimated = {n: acc[split][n]["est"][method] for n in policies}
            rho, picked, regret = ranking(estimated, truth)
            print(f"{f'{split}, {method.upper()}':<40}{rho:>9.3f}{picked:>10}{regret:>10.4f}")
    for method in ("dr", "mdr"):
        per_seed = [
            ranking({n: calib[n][method][s] for n in policies}, truth) for s in range(seeds)
        ]
        rhos, regrets = [r[0] for r in per_seed], [r[2] for r in per_seed]
        print(
            f"{f'calibration draws (mean of {seeds}), {method.upper()}':<40}"
            f"{np.mean(rhos):>9.3f}{'':>10}{np.mean(regrets):>10.4f}"
            f"   (regret 0 in {100 * np.mean(np.array(regrets) == 0):.0f}%)"
        )
    print(f"\nexact optimum {world.optimal_value():.3f}; total {time.perf_counter() - start:.0f}s")
    from peers import print_targets

    print_targets(missed)


if __name__ == "__main__":
    main()

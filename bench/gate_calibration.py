"""Does the regression gate's decision hold against the simulator's exact truth?

A guardrail of ``evals.gates`` passes iff the one-sided (1 − α) bootstrap-t lower bound of
Δ = M(candidate) − M(baseline) is above −ε (on heavy tails, the lower of it and Catoni's
bound). This bench runs that decision (``decide`` with a one-check policy on
``policy_value``, ε = ``MARGIN`` absolute, α = 0.05, the gate's default 2000 resamples) on
candidates whose TRUE Δ is known exactly, and counts how often it ships:

1. false ship at the margin: true Δ = −ε exactly; the pass (ship) rate must be ≤ α;
2. power: true Δ ∈ {−0.5ε, 0, +0.5ε, +ε, +2ε} (0.5ε … 3ε above the margin): the pass rate;
3. a regression hidden in one slice: the candidate is the baseline except for Rust users (about
   10% of sessions), where its true Δ is −8ε, so that the overall true Δ is about −0.8ε (inside
   the margin: the overall check has no right to block it); the block rate without and with
   ``slices=["language"]`` on the check (Holm over the five languages), which must detect it in
   ≥ 80% of repetitions.

The world is ``CodingAssistantWorld(SimulateConfig())`` (seed 0, 300 users, γ = 0.95). The
baseline is the latest logged checkpoint, assist-v3 (temperature 0.8). The candidates are one
family, (1 − λ)·assist-v3 at temperature ``COLD_TEMPERATURE`` + λ·uniform, mixed per decision:
sharper than the baseline where it is sure, with more random suggestions (λ = 0 is Δ ≈ +0.11,
λ = 1 is uniform, Δ ≈ −1.06), so that even the Δ = 0 candidate differs from the baseline. The
hidden regression is assist-v3 outside the slice and (1 − λ)·assist-v3 + λ·uniform in it. Every
λ is found by bisection on ``world.true_values`` (exact backward induction over the world's
finite latent state, checked here against a Monte Carlo rollout) until |true Δ − target|
≤ ``TOLERANCE``. The slice's own true Δ is the overall Δ over the slice's session share
(outside the slice the two policies are the same, and a user's language never changes).

Each repetition draws fresh sessions of the logging mixture (each session under a uniformly
drawn checkpoint, ``bench.ope_accuracy.fresh_sessions``: in memory, never cut off) and gives
every episode one of two values, with the exact logged propensities (w_t = Π_{k≤t}
π(a_k|s_k)/μ(a_k|s_k), w_{−1} = 1), both unbiased for the episode's value under the target:

* ``--estimator dr_exact`` (default): per-decision doubly robust with the EXACT Q^π of each
  policy, an oracle value model standing in for a well-fitted FQE,
  Σ_t γ^t [w_t (r_t − Q^π(s_t, a_t)) + w_{t−1} V^π(s_t)] (``evals.ope.estimators.dr_estimate``).
  Q^π_t(s, a) comes from the backward induction of ``world.true_values`` kept at every step
  (:func:`exact_q_tables`; the world keeps only V_0), read at each logged step's latent state
  (user, task, step, fatigue, context), which the observation determines, hidden per-user effects
  included (the user is identified by their features, ``world.decode_observation``). Checked on
  one fresh log of ``MONTE_CARLO_SESSIONS`` sessions: the mean of V^π(s_0) must match the exact
  J(π) (the tables' horizon, discount and states are right) and so must the mean DR value.
* ``--estimator pdis``: per-decision importance sampling Σ_t γ^t w_t r_t
  (``evals.ope.estimators.pdis_estimate``), no value model.
* ``--estimator mdr_exact``: marginalised DR (the estimator of the default gate policy) with the
  exact Q^π and the exact state ratios d^π_t(z, f)/d^μ_t(z, f), μ the uniform checkpoint
  mixture, by forward induction over the latent states (:func:`state_ratio_tables`); the cumulative
  weight w_{t−1} is replaced by that ratio (``marginal_dr_estimate``). Checked like dr_exact.

Exact Q does NOT make these values light-tailed here. With Q exact, DR's per-episode value is
V^π(s_0) + Σ_t γ^t w_t (r_t + γ V^π(s_{t+1}) − Q^π(s_t, a_t)): it removes the variance of the
target's own action draws, but each step's reward and transition noise is still multiplied by
the trajectory weight w_t, and on these logs (a session under assist-v1 valued for assist-v3
reaches w ≈ 10⁴) that noise is most of the variance. On-policy (w = 1) DR's per-episode sd is
1.52 against 1.56 for the return (measured once); on 100000 mixture sessions it is 5.8 against
PDIS's 5.4 (the check prints both), and the median tail ratio of the paired Δ is about 70 with
either estimator, so the guard decides nearly every comparison of both (``heavy`` ≥ 0.995 on
every row of 200 repetitions): on the hull of the bootstrap-t and Catoni's robust bounds
(``evals.gates.decide.compare``), where the old veto held every such pass back.

Paired: candidate and baseline valued on the SAME episodes, keyed by episode id (the gate pairs
them). Unpaired: each on its own fresh log of the same size (keys differ, so the gate uses the
Welch bootstrap-t). The episode's language is its slice value. The default of 3000 sessions per
log (about 300 of them Rust) lets 200 repetitions run in about four and a half minutes on two
idle cores with either estimator (eight when they are shared), the bisection (about 80 s) and the
checks included; the same logs serve every scenario of a repetition, so the rates are correlated
across rows, not within one.

Reported per row: pass (ship) rate ± its Monte Carlo standard error sqrt(p̂(1 − p̂)/R), block and
inconclusive rates, the mean of Δ̂ over the repetitions (± its standard error), which should match
the true Δ since the estimators are unbiased, the sd of Δ̂ over the repetitions (the ŝe the gate's
interval should be built on) and the median ŝe it was built on; then the tail diagnostics of the
gate's overall comparison (``Comparison.tail_ratio`` and ``largest_unit_share``, medians over the
repetitions) and ``heavy``, the share of repetitions in which some comparison of the check (a
slice's included) is over both of the guard's limits, ``max_tail_ratio`` and ``max_unit_share``
(with the guard on, such a comparison is decided on the hull). Per-episode values on the mixture
logs are heavy-tailed (a few episodes with large trajectory weights carry most of the variance), so
a typical draw under-states its ŝe; ``sd Δ̂`` against ``med ŝe`` shows by how much. Targets: at the
margin (paired and unpaired, guard on), ``TARGET MISSED`` when the pass rate p̂ > α + 2·sqrt(α(1 −
α)/R), i.e. the standard error taken at the null rate α (a one-sided binomial z-test at about 2.3%);
for the hidden regression with slice checks (guard on), when the block rate < 80%; and for the
exactness checks, |z| > 4.

    .venv/bin/python bench/gate_calibration.py                   # dr_exact, 200 reps, 3000 sessions
    .venv/bin/python bench/gate_calibration.py --quick           # 40 repetitions (smoke run)
    .venv/bin/python bench/gate_calibration.py --estimator pdis  # importance sampling alone
    .venv/bin/python bench/gate_calibration.py --reps 500 --sessions 2000 --workers 2 --seed 1

Always exits 0; a missed target prints ``TARGET MISSED: ...``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.ope_accuracy import UniformPolicy, WithNormaliser, fresh_sessions  # noqa: E402
from evals.gates.decide import Comparison, Measurement, UnitValues, decide  # noqa: E402
from evals.gates.policy import GateCheck, GatePolicy  # noqa: E402
from evals.ope.episodes import pad_episodes  # noqa: E402
from evals.ope.estimators import (  # noqa: E402
    dr_estimate,
    marginal_dr_estimate,
    pdis_estimate,
)
from evals.ope.evaluate import step_ratios  # noqa: E402
from evals.records import MetricRecord  # noqa: E402
from models.offline.replay import ObsNormaliser  # noqa: E402
from pipeline.config import SimulateConfig  # noqa: E402
from pipeline.simulate.world import (  # noqa: E402
    FEATURE_NAMES,
    LANGUAGES,
    N_ACTIONS,
    TASK_TYPES,
    CodingAssistantWorld,
)

ALPHA = 0.05
MARGIN = 0.05  # ε in policy-value units (the baseline's true value is 0.588)
BASELINE = "assist-v3"
COLD_TEMPERATURE = 0.5
POWER_DELTAS = (-0.5, 0.0, 0.5, 1.0, 2.0)  # true Δ in units of ε
SLICE_KEY = "language"
SLICE_VALUE = "rust"
SLICE_DELTA = -8.0  # the slice's own true Δ, in units of ε
DETECTION_TARGET = 0.80
TOLERANCE = 1e-5  # on |true Δ − target| (the brief asks for 1e-4)
MONTE_CARLO_SESSIONS = 100_000
METRIC = "policy_value"
ESTIMATORS = {  # --estimator -> what the table says and the metric record's method
    "dr_exact": ("per-decision DR with the exact Q^π (oracle value model)", "dr+exact_q"),
    "pdis": ("per-decision importance sampling, no value model", "pdis"),
    "mdr_exact": (
        "marginalised DR with the exact Q^π and the exact state ratios d^π_t/d^μ_t",
        "mdr+exact",
    ),
    "mdr_refit": (
        "marginalised DR end to end: FQE and the state ratios refitted on every log by the ope "
        "stage's own code (evaluate_targets, cross-fitted over every episode)",
        "mdr",
    ),
}
REFIT_SCENARIOS = ("margin", "power +1ε", "power +2ε")  # mdr_refit's rows: 4 fits per log
GUARD_TAIL_RATIO = GatePolicy.model_fields["max_tail_ratio"].default
GUARD_UNIT_SHARE = GatePolicy.model_fields["max_unit_share"].default


@dataclass(frozen=True)
class Defaults:
    reps: int
    sessions: int


FULL = Defaults(200, 3000)
QUICK = Defaults(40, 3000)


# ---- policies ---------------------------------------------------------------------------------
class LastCall:
    """A policy that remembers its last answer: ``world.true_values`` hands every policy the
    same observation array at a step, so a bisection over many mixtures of the same components
    computes each component once per step. The array is held, so ``is`` cannot be fooled by a
    recycled id."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self._obs: np.ndarray | None = None
        self._probs: np.ndarray | None = None

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        if obs is not self._obs:
            self._obs, self._probs = obs, np.asarray(self.policy.action_probs(obs), np.float64)
        return self._probs


@dataclass(frozen=True)
class MixedPolicy:
    """π(a|s) = (1 − λ)·π_a(a|s) + λ·π_b(a|s) at every decision."""

    first: Any
    second: Any
    weight: float  # λ

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        lam = self.weight
        return (1.0 - lam) * self.first.action_probs(obs) + lam * self.second.action_probs(obs)


@dataclass(frozen=True)
class SlicePolicy:
    """``inside`` where the one-hot observation column ``column`` is set, ``outside`` elsewhere."""

    inside: Any
    outside: Any
    column: int

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        inside = obs[:, self.column] == 1.0
        return np.where(
            inside[:, None], self.inside.action_probs(obs), self.outside.action_probs(obs)
        )


@dataclass
class Setup:
    """The world, the baseline and the candidates of every scenario with their true Δ."""

    world: CodingAssistantWorld
    baseline: Any
    baseline_value: float  # nan in the workers, which need no truth
    candidates: dict[str, Any]  # scenario -> policy
    true_delta: dict[str, float]
    slice_share: float
    exact_q: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # dr/mdr_exact:
    # BASELINE and every scenario -> Q^π_t(s, a) [H, S, K] over the latent states (exact_q_tables)
    state_ratio: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # mdr_exact:
    # BASELINE and every scenario -> d^π_t / d^μ_t [H, Z·F] (state_ratio_tables)


def make_world() -> CodingAssistantWorld:
    return CodingAssistantWorld(SimulateConfig())


def families(
    world: CodingAssistantWorld,
) -> tuple[Any, Callable[[float], Any], Callable[[float], Any]]:
    """(baseline, λ ↦ candidate, λ ↦ hidden-slice candidate), components shared and cached."""
    base = LastCall(next(c for c in world.checkpoints if c.name == BASELINE))
    cold = LastCall(dataclasses.replace(base.policy, temperature=COLD_TEMPERATURE))
    uniform = LastCall(UniformPolicy(N_ACTIONS))
    column = FEATURE_NAMES.index(f"{SLICE_KEY}={SLICE_VALUE}")
    return (
        base,
        lambda lam: MixedPolicy(cold, uniform, lam),
        lambda lam: SlicePolicy(MixedPolicy(base, uniform, lam), base, column),
    )


def slice_share(world: CodingAssistantWorld) -> float:
    """P(a session's user speaks SLICE_VALUE) = Σ_u activity_u over those users."""
    pop = world.population
    return float(pop.activity[pop.language == LANGUAGES.index(SLICE_VALUE)].sum())


def bisect_weights(
    world: CodingAssistantWorld,
    family: Sequence[Callable[[float], Any]],
    targets: Sequence[float],
    offset: float,
    tolerance: float,
    max_rounds: int = 60,
) -> tuple[list[float], list[float]]:
    """λ_i ∈ [0, 1] with |true_value(family_i(λ_i)) − offset − target_i| ≤ tolerance, all
    bisected together (one ``true_values`` pass per round). Returns (λ, the Δ each reaches)."""
    m = len(targets)
    lo, hi = np.zeros(m), np.ones(m)
    ends = world.true_values([f(x) for f in family for x in (0.0, 1.0)])
    at_lo = np.array(ends[0::2]) - offset
    at_hi = np.array(ends[1::2]) - offset
    goal = np.asarray(targets, dtype=np.float64)
    if ((goal - at_lo) * (goal - at_hi) > 0).any():
        raise ValueError(f"targets {goal} outside the families' ranges [{at_lo}, {at_hi}]")
    decreasing = at_hi < at_lo
    mid, reached = (lo + hi) / 2, np.full(m, np.inf)
    for _ in range(max_rounds):
        mid = (lo + hi) / 2
        reached = np.array(world.true_values([f(x) for f, x in zip(family, mid, strict=True)]))
        reached -= offset
        if (np.abs(reached - goal) <= tolerance).all():
            break
        above = (reached > goal) == ~decreasing  # the root is below mid
        hi, lo = np.where(above, mid, hi), np.where(above, lo, mid)
    else:
        raise RuntimeError(f"bisection did not reach {tolerance}: {reached - goal}")
    return [float(x) for x in mid], [float(x) for x in reached]


def build_setup(verbose: bool) -> tuple[Setup, dict[str, float]]:
    """Find every scenario's λ; return the setup and the λs (what a worker rebuilds it from)."""
    world = make_world()
    base, family, slice_family = families(world)
    base_value = world.true_value(base)
    share = slice_share(world)
    names = ["margin"] + [f"power {k:+g}ε" for k in POWER_DELTAS] + ["hidden slice"]
    targets = [-MARGIN] + [k * MARGIN for k in POWER_DELTAS] + [SLICE_DELTA * MARGIN * share]
    fams = [family] * (len(names) - 1) + [slice_family]
    t0 = time.perf_counter()
    weights, reached = bisect_weights(world, fams, targets, base_value, TOLERANCE)
    if verbose:
        print(
            f"world: SimulateConfig() (seed {world.config.seed}, {world.config.users} users, "
            f"γ = {world.config.gamma}); baseline {BASELINE} true value {base_value:.6f}; "
            f"ε = {MARGIN} absolute, α = {ALPHA}; λ by bisection ({time.perf_counter() - t0:.0f}s)"
        )
        print(f"{'scenario':<14}{'λ':>10}{'true value':>12}{'true Δ':>11}{'target Δ':>11}")
        for name, lam, delta, target in zip(names, weights, reached, targets, strict=True):
            print(
                f"{name:<14}{lam:>10.6f}{base_value + delta:>12.6f}{delta:>+11.6f}{target:>+11.6f}"
            )
        print(
            f"hidden slice: {SLICE_KEY}={SLICE_VALUE} holds {share:.1%} of sessions; its own true "
            f"Δ = {reached[-1] / share:+.6f} ({reached[-1] / share / MARGIN:+.2f}ε)"
        )
    by_name = dict(zip(names, weights, strict=True))
    truth = dict(zip(names, reached, strict=True))
    return _setup(world, by_name, base_value, truth), by_name


def _setup(
    world: CodingAssistantWorld,
    weights: dict[str, float],
    baseline_value: float,
    true_delta: dict[str, float],
) -> Setup:
    base, family, slice_family = families(world)
    candidates = {
        name: (slice_family if name == "hidden slice" else family)(lam)
        for name, lam in weights.items()
    }
    return Setup(world, base, baseline_value, candidates, true_delta, slice_share(world))


def check_exact(setup: Setup) -> list[str]:
    """Backward induction against an on-policy Monte Carlo mean: |MC − exact| ≤ 4 SE."""
    missed = []
    print(f"exact values against {MONTE_CARLO_SESSIONS} on-policy Monte Carlo sessions:")
    for seed, (name, (policy, exact)) in enumerate(shown_policies(setup).items()):
        mc, se = setup.world.monte_carlo_value(policy, MONTE_CARLO_SESSIONS, seed=seed)
        z = (mc - exact) / se
        print(f"  {name:<14} exact {exact:.5f}  MC {mc:.5f} ± {se:.5f}  z = {z:+.2f}")
        if abs(z) > 4:
            missed.append(f"exact value of {name} {exact:.5f} is {z:+.1f} SE from Monte Carlo")
    return missed


def shown_policies(setup: Setup) -> dict[str, tuple[Any, float]]:
    """The policies the exactness checks show, {name: (policy, exact value)}."""
    base_value = setup.baseline_value
    shown = {BASELINE: (setup.baseline, base_value)}
    for name in ("margin", "hidden slice"):
        shown[name] = (setup.candidates[name], base_value + setup.true_delta[name])
    return shown


def check_exact_q(setup: Setup, seed: int) -> list[str]:
    """On one fresh log of MONTE_CARLO_SESSIONS mixture sessions: the mean of V^π(s_0) from
    the Q^π tables against the exact J(π) (the tables' horizon, discount and latent states are
    right), and the mean of the per-episode DR values against it (unbiased), |z| ≤ 4 each; the
    per-episode sd of DR and PDIS beside them."""
    world, gamma = setup.world, setup.world.config.gamma
    shown = shown_policies(setup)
    policies = [policy for policy, _ in shown.values()]
    tables = exact_q_tables(world, policies, gamma)
    ratios = state_ratio_tables(world, policies)
    data = fresh_sessions(world, MONTE_CARLO_SESSIONS, np.random.default_rng([seed, 99]))
    log = make_log(world, data, "")
    first = np.flatnonzero(np.r_[True, data.episode[1:] != data.episode[:-1]])
    if (log.step[first] != 0).any():
        raise AssertionError("an episode's first logged step decodes to t > 0")
    print(
        f"exact Q^π against the exact value on {MONTE_CARLO_SESSIONS} fresh mixture sessions "
        f"(sd: per episode):"
    )
    missed = []
    for (name, (policy, exact)), table, ratio in zip(shown.items(), tables, ratios, strict=True):
        q_first = table[log.step[first], log.state[first]].astype(np.float64)
        v0 = (np.asarray(policy.action_probs(data.obs[first])) * q_first).sum(axis=1)
        dr = episode_values(policy, log, gamma, table)
        mdr = episode_values(policy, log, gamma, table, ratio)
        pdis = episode_values(policy, log, gamma)
        cells = []
        for label, values in (("mean V(s0)", v0), ("DR", dr), ("MDR", mdr)):
            mean, se = float(values.mean()), float(values.std(ddof=1) / math.sqrt(len(values)))
            z = (mean - exact) / se
            cells.append(f"{label} {mean:.5f} ± {se:.5f} z = {z:+.2f}")
            if abs(z) > 4:
                missed.append(f"{label} of {name} {mean:.5f} is {z:+.1f} SE from exact {exact:.5f}")
        print(
            f"  {name:<14} exact {exact:.5f}  {'  '.join(cells)}  sd DR {dr.std(ddof=1):.3f} "
            f"MDR {mdr.std(ddof=1):.3f} PDIS {pdis.std(ddof=1):.3f}"
        )
    return missed


# ---- exact Q^π ---------------------------------------------------------------------------------
def exact_q_tables(
    world: CodingAssistantWorld, policies: Sequence[Any], gamma: float
) -> np.ndarray:
    """Q^π_t(s, a) of every policy at every step t and latent state s = (z, f, c), by the
    backward induction of ``world.true_values`` (``CodingAssistantWorld._backward_chunk``, which
    keeps only V_0), float32 [P, H, S, K]:

        Q_t(s, a) = r̄(s, a) + γ Σ_f′ P(f′ | s, a)(1 − leave(f′)) Σ_c′ P(c′ | z) V_{t+1}(z, f′, c′),
        V_t(s) = Σ_a π(a | o_t(s)) Q_t(s, a),  Q_{H−1} = r̄,

    s indexed as in :func:`latent_states`. About 28 MB a policy for the default world."""
    p = world.params
    users, tasks, _ = world.session_types()
    nz, nf, nm, horizon = len(users), p.fatigue_levels, world.n_contexts, world.horizon
    grid_z, grid_f, grid_c = world.state_grid(nz)
    u, k = users[grid_z], tasks[grid_z]
    reward = world.expected_reward(u, k, grid_f, grid_c)  # [S, K]
    stays = world.fatigue_transition(u, k, grid_f, grid_c) * (1.0 - world.leave_prob(np.arange(nf)))
    context = world.context_probs(tasks)  # [Z, M]
    q = np.zeros((len(policies), horizon, len(grid_z), N_ACTIONS), dtype=np.float32)
    v_next = np.zeros((len(policies), nz, nf, nm))
    for t in range(horizon - 1, -1, -1):
        obs = world.observe(u, k, np.full(len(u), t), grid_f, grid_c)
        for i, policy in enumerate(policies):
            q_t = reward
            if t < horizon - 1:
                next_value = np.einsum("zfm,zm->zf", v_next[i], context)  # E_c′ V_{t+1}(z, f′, c′)
                q_t = reward + gamma * np.einsum("skf,sf->sk", stays, next_value[grid_z])
            q[i, t] = q_t
            probs = np.asarray(policy.action_probs(obs), dtype=np.float64)
            v_next[i] = (probs * q_t).sum(axis=1).reshape(nz, nf, nm)
    return q


def state_occupancy(world: CodingAssistantWorld, policies: Sequence[Any]) -> np.ndarray:
    """d^π_t(z, f): the probability that a session of type z is still running at step t with
    fatigue f, [P, H, Z, F], by forward induction over the world's latent states (the context
    is drawn afresh each step given the task, so it needs no tracking)."""
    users, tasks, weights = world.session_types()
    nz, nf, nm = len(users), world.params.fatigue_levels, world.n_contexts
    grid_z, grid_f, grid_c = world.state_grid(nz)
    u, k = users[grid_z], tasks[grid_z]
    stays = world.fatigue_transition(u, k, grid_f, grid_c) * (1.0 - world.leave_prob(np.arange(nf)))
    context = world.context_probs(tasks)  # [Z, M]
    d = np.zeros((len(policies), world.horizon, nz, nf))
    d[:, 0, :, 0] = weights
    for t in range(world.horizon - 1):
        obs = world.observe(u, k, np.full(len(u), t), grid_f, grid_c)
        for i, policy in enumerate(policies):
            probs = np.asarray(policy.action_probs(obs), dtype=np.float64)
            moves = np.einsum("sk,skf->sf", probs, stays).reshape(nz, nf, nm, nf)
            d[i, t + 1] = np.einsum("zf,zm,zfmg->zg", d[i, t], context, moves)
    return d


def state_ratio_tables(world: CodingAssistantWorld, policies: Sequence[Any]) -> np.ndarray:
    """d^π_t(z, f) / d^μ_t(z, f), μ the uniform mixture of the logged checkpoints (each session
    logs under one), float32 [P, H, Z·F]; 0 where no logged session can be."""
    d_pi = state_occupancy(world, policies)
    d_mu = state_occupancy(world, world.checkpoints).mean(axis=0)
    ratio = np.divide(d_pi, d_mu[None], out=np.zeros_like(d_pi), where=d_mu[None] > 0)
    return ratio.reshape(len(policies), world.horizon, -1).astype(np.float32)


def latent_states(world: CodingAssistantWorld, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(step t, latent state index s = (z·F + f)·M + c with z = user·|tasks| + task) of each
    logged observation. The observation determines the latent state, hidden per-user effects
    included: the user is identified by their features (``world.decode_observation``)."""
    users, tasks, steps, fatigue, contexts = world.decode_observation(obs)
    session_type = users * len(TASK_TYPES) + tasks
    state = (session_type * world.params.fatigue_levels + fatigue) * world.n_contexts + contexts
    return steps, state


@dataclass(frozen=True)
class Log:
    """One fresh log with what every estimate on it shares: latent states, slices, unit keys."""

    data: Any  # Transitions
    step: np.ndarray  # [N] t of each logged step
    state: np.ndarray  # [N] latent state index (latent_states)
    language: np.ndarray  # [n episodes]
    keys: np.ndarray  # [n episodes]
    contexts: int  # M of the state layout s = (z·F + f)·M + c


def make_log(world: CodingAssistantWorld, data: Any, prefix: str) -> Log:
    step, state = latent_states(world, data.obs)
    keys = np.char.add(prefix, np.unique(data.episode).astype(str))
    return Log(data, step, state, episode_slices(data), keys, world.n_contexts)


# ---- one repetition ---------------------------------------------------------------------------
def episode_values(
    policy: Any,
    log: Log,
    gamma: float,
    q_table: np.ndarray | None = None,
    ratio_table: np.ndarray | None = None,
) -> np.ndarray:
    """Per-episode values of ``policy`` with the logged propensities, [n episodes]: PDIS
    Σ_t γ^t w_t r_t without ``q_table``; with Q^π's table [H, S, K], per-decision DR
    Σ_t γ^t [w_t (r_t − Q^π(s_t, a_t)) + w_{t−1} V^π(s_t)], V^π(s) = Σ_a π(a|s) Q^π(s, a);
    with the state-ratio table [H, Z·F] too, marginalised DR, w_{t−1} replaced by
    d^π_t(s_t)/d^μ_t(s_t) (``marginal_dr_estimate``). All are unbiased for the episode's value
    under the target (the logs are never cut off)."""
    data = log.data
    ratio, target_probs, _, _ = step_ratios(policy, data)
    if q_table is None:
        return pdis_estimate(pad_episodes(data.episode, data.reward, ratio), gamma).per_episode()
    q = q_table[log.step, log.state].astype(np.float64)  # [N, K]
    q_taken = q[np.arange(len(q)), data.action]
    v = (target_probs * q).sum(axis=1)
    if ratio_table is None:
        episodes = pad_episodes(data.episode, data.reward, ratio, q_taken, v)
        return dr_estimate(episodes, gamma).per_episode()
    weight = ratio_table[log.step, log.state // log.contexts].astype(np.float64)
    episodes = pad_episodes(data.episode, data.reward, ratio, q_taken, v, state_ratio=weight)
    return marginal_dr_estimate(episodes, gamma).per_episode()


def refit_values(policies: dict[str, Any], data: Any) -> dict[str, np.ndarray]:
    """Per-episode MDR values of every policy as the ope stage computes them on ``data``
    (``evaluate_targets``: FQE and the state ratios fitted and cross-fitted over all of its
    episodes, one process, one thread), in episode order."""
    from evals.ope.config import OPEConfig
    from pipeline.stages.ope import evaluate_targets

    config = OPEConfig(workers=1)
    evaluate = np.ones(len(data.episode), dtype=bool)
    normaliser = ObsNormaliser.fit(data.obs)
    targets = {name: (WithNormaliser(p, normaliser), name) for name, p in policies.items()}
    results = evaluate_targets(targets, data, evaluate, config)
    return {
        name: result.per_episode["mdr"].astype(np.float64)
        for name, result in zip(targets, results, strict=True)
    }


def episode_slices(data: Any) -> np.ndarray:
    """The language of each episode (its first step's one-hot), in episode order."""
    first = np.flatnonzero(np.r_[True, data.episode[1:] != data.episode[:-1]])
    columns = [FEATURE_NAMES.index(f"{SLICE_KEY}={v}") for v in LANGUAGES]
    return np.array(LANGUAGES)[data.obs[first][:, columns].argmax(1)]


def measurement(values: np.ndarray, log: Log, method: str) -> Measurement:
    record = MetricRecord(
        name=METRIC,
        value=values.mean(),
        method=method,
        n=len(values),
        higher_is_better=True,
        reliable=True,
    )
    return Measurement(record, UnitValues(log.keys, values, {SLICE_KEY: log.language}))


def gate_verdict(
    candidate: Measurement, baseline: Measurement, slices: bool, guard: bool = True
) -> tuple[str, Comparison, bool]:
    """The gate's verdict on one guardrail check, its overall comparison, and whether the
    heavy-tail guard (at the policy's defaults: the hull of the bootstrap-t and Catoni bounds)
    decides some comparison of the check (overall or a slice's); ``guard = False`` switches the
    guard off to show what it buys (the third item then says where it would have decided)."""
    check = GateCheck(
        name="policy_value_guardrail",
        metric=METRIC,
        role="guardrail",
        margin=MARGIN,
        alpha=ALPHA,
        slices=[SLICE_KEY] if slices else [],
    )
    sides = {"candidate": candidate, "baseline": baseline}
    policy = (
        GatePolicy(checks=[check]) if guard else GatePolicy(checks=[check], max_tail_ratio=1e12)
    )
    decision = decide(policy, lambda t, _c: sides[t], "candidate", "baseline")
    result = decision.checks[0]
    assert result.comparison is not None
    comparisons = [result.comparison] + [s.comparison for s in result.slices if s.comparison]
    heavy = any(  # evals.gates.decide.compare's rule
        c.tail_ratio > GUARD_TAIL_RATIO and c.largest_unit_share > GUARD_UNIT_SHARE
        for c in comparisons
    )
    if guard and heavy != any(c.heavy_tailed for c in comparisons):
        raise AssertionError("the gate's heavy-tail rule changed: update gate_verdict")
    return decision.verdict, result.comparison, heavy


_SETUP: Setup | None = None
_ESTIMATOR = "dr_exact"


def with_exact_q(setup: Setup, state_ratios: bool = False) -> Setup:
    """``setup`` with the Q^π tables of its baseline and every candidate (dr_exact), and their
    state-ratio tables (mdr_exact)."""
    names = [BASELINE, *setup.candidates]
    policies = [setup.baseline, *setup.candidates.values()]
    tables = exact_q_tables(setup.world, policies, setup.world.config.gamma)
    ratios = state_ratio_tables(setup.world, policies) if state_ratios else []
    return dataclasses.replace(
        setup,
        exact_q=dict(zip(names, tables, strict=True)),
        state_ratio=dict(zip(names, ratios, strict=False)),
    )


def _init_worker(weights: dict[str, float], estimator: str) -> None:
    global _SETUP, _ESTIMATOR
    _SETUP, _ESTIMATOR = _setup(make_world(), weights, math.nan, {}), estimator
    if estimator == "mdr_refit":
        kept = {k: v for k, v in _SETUP.candidates.items() if k in REFIT_SCENARIOS}
        _SETUP = dataclasses.replace(_SETUP, candidates=kept)
    if estimator in ("dr_exact", "mdr_exact"):
        _SETUP = with_exact_q(_SETUP, state_ratios=estimator == "mdr_exact")


@dataclass(frozen=True)
class Outcome:
    """One scenario row of one repetition: the gate's verdict, Δ̂ and the ŝe it was judged by,
    the tail ratio and largest unit share of the per-unit values behind the overall comparison,
    and whether the guard held (or, off, would have held) some comparison of the check."""

    verdict: str
    delta: float
    se: float
    tail_ratio: float = math.nan
    unit_share: float = math.nan
    heavy: bool = False


def delta_and_se(candidate: np.ndarray, baseline: np.ndarray, paired: bool) -> tuple[float, float]:
    """Δ̂ and the gate's ŝe: sd(c − b)/√n paired, √(s_c²/n_c + s_b²/n_b) unpaired
    (``evals.gates.stats.paired_delta`` / ``unpaired_delta``)."""
    if paired:
        d = candidate - baseline
        return float(d.mean()), float(d.std(ddof=1) / math.sqrt(len(d)))
    se = math.sqrt(candidate.var(ddof=1) / len(candidate) + baseline.var(ddof=1) / len(baseline))
    return float(candidate.mean() - baseline.mean()), se


def one_repetition(task: tuple[int, int, int]) -> dict[str, Outcome]:
    """Every scenario on fresh logs of the logging mixture, {row "scenario|pairing|slices|guard":
    …}; row "slice units" holds Δ̂ and ŝe of the hidden regression on the slice's own units."""
    seed, rep, sessions = task
    setup = _SETUP
    assert setup is not None
    world, gamma = setup.world, setup.world.config.gamma
    method = ESTIMATORS[_ESTIMATOR][1]
    logs = [
        make_log(
            world, fresh_sessions(world, sessions, np.random.default_rng([seed, rep, s])), f"{s}-"
        )
        for s in (0, 1)
    ]

    refitted: dict[tuple[str, int], np.ndarray] = {}
    if _ESTIMATOR == "mdr_refit":
        everyone = {BASELINE: setup.baseline, **setup.candidates}
        refitted = {(k, 0): v for k, v in refit_values(everyone, logs[0].data).items()}
        refitted[(BASELINE, 1)] = refit_values({BASELINE: setup.baseline}, logs[1].data)[BASELINE]

    def measured(name: str, policy: Any, side: int) -> Measurement:
        if refitted:
            return measurement(refitted[(name, side)], logs[side], method)
        values = episode_values(
            policy, logs[side], gamma, setup.exact_q.get(name), setup.state_ratio.get(name)
        )
        return measurement(values, logs[side], method)

    def outcome(
        cand: Measurement, base: Measurement, paired: bool, slices: bool, guard: bool
    ) -> Outcome:
        verdict, comparison, heavy = gate_verdict(cand, base, slices, guard)
        delta_se = delta_and_se(cand.units.values, base.units.values, paired)
        return Outcome(
            verdict, *delta_se, comparison.tail_ratio, comparison.largest_unit_share, heavy
        )

    base = [measured(BASELINE, setup.baseline, s) for s in (0, 1)]
    out: dict[str, Outcome] = {}
    for name, policy in setup.candidates.items():
        cand = measured(name, policy, 0)
        pairings = (
            {"paired": base[0]}
            if name == "hidden slice"
            else {"paired": base[0], "unpaired": base[1]}
        )
        slicings = ["-", SLICE_KEY] if name == "hidden slice" else ["-"]
        for pairing, baseline in pairings.items():
            for slices in slicings:
                for guard in ("on", "off"):
                    key = f"{name}|{pairing}|{slices}|{guard}"
                    paired = pairing == "paired"
                    out[key] = outcome(cand, baseline, paired, slices != "-", guard == "on")
        if name == "hidden slice":
            inside = logs[0].language == SLICE_VALUE
            c, b = cand.units.values[inside], base[0].units.values[inside]
            out["slice units"] = Outcome("", *delta_and_se(c, b, True))
    return out


# ---- report -----------------------------------------------------------------------------------
def report(
    rows: dict[str, list[Outcome]], truth: dict[str, float], share: float, estimator: str
) -> list[str]:
    """The table and the missed targets. ``sd Δ̂`` is the spread of Δ̂ over the repetitions, the
    ŝe the gate's interval should have had; ``med ŝe`` the median ŝe it was given; ``tail`` and
    ``share`` the medians of the overall comparison's tail ratio and largest unit share;
    ``heavy`` the share of repetitions in which the guard held back (or, off, would have held
    back) some comparison of the check, a slice's included."""
    missed = []
    print(
        f"\ngate verdicts on per-episode {estimator} values "
        f"({ESTIMATORS[estimator][0]}); guard (on): when tail ratio > "
        f"{GUARD_TAIL_RATIO:g} and largest unit share > {GUARD_UNIT_SHARE:g}, decided on the "
        "hull of the bootstrap-t and Catoni bounds; off: bootstrap-t alone"
    )
    print(
        f"\n{'scenario':<14}{'pairing':<10}{'slices':<10}{'guard':<7}{'true Δ':>9}{'margin':>8}"
        f"{'reps':>6}"
        f"{'ship ± MCSE':>16}{'block':>7}{'inconcl':>8}{'mean Δ̂ ± se':>19}{'sd Δ̂':>8}"
        f"{'med ŝe':>8}{'tail':>7}{'share':>7}{'heavy':>7}"
    )
    for row, outcomes in rows.items():
        if row == "slice units":
            continue
        name, pairing, slices, guard = row.split("|")
        r = len(outcomes)
        verdicts = np.array([o.verdict for o in outcomes])
        ship, block = float((verdicts == "ship").mean()), float((verdicts == "block").mean())
        inconclusive = float((verdicts == "inconclusive").mean())
        mcse = math.sqrt(ship * (1 - ship) / r)
        print(
            f"{name:<14}{pairing:<10}{slices:<10}{guard:<7}{truth[name]:>+9.4f}{-MARGIN:>+8.3f}"
            f"{r:>6}"
            f"{ship:>9.3f} ± {mcse:.3f}{block:>7.3f}{inconclusive:>8.3f}"
            f"{_spread(outcomes)}{_tails(outcomes)}"
        )
        if name == "margin" and guard == "on":
            limit = ALPHA + 2 * math.sqrt(ALPHA * (1 - ALPHA) / r)
            if ship > limit:
                missed.append(
                    f"false ship at the margin ({pairing}): {ship:.3f} ± {mcse:.3f} > α + "
                    f"2·sqrt(α(1−α)/R) = {limit:.3f} (R = {r})"
                )
        if name == "hidden slice" and slices != "-" and guard == "on" and block < DETECTION_TARGET:
            missed.append(
                f"hidden {SLICE_KEY}={SLICE_VALUE} regression (slice Δ "
                f"{truth[name] / share:+.4f}) blocked in {block:.1%} < {DETECTION_TARGET:.0%} of "
                f"{r} reps with slice checks"
            )
    if "slice units" in rows:
        print(
            f"{'  its ' + SLICE_KEY + '=' + SLICE_VALUE + ' units':<34}"
            f"{truth['hidden slice'] / share:>+9.4f}{'':>44}{_spread(rows['slice units'])}"
        )
    return missed


def plot_power(
    rows: dict[str, list[Outcome]], truth: dict[str, float], path: Path, estimator: str
) -> None:
    """Ship rate (solid) and block rate (dashed) against the true Δ, one line per pairing and
    guard, the margin −ε and ±2 MCSE around α marked: the gate's power curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves: dict[tuple[str, str], list[tuple[float, float, float, int]]] = {}
    for row, outcomes in rows.items():
        if row == "slice units":
            continue
        name, pairing, slices, guard = row.split("|")
        if name == "hidden slice":
            continue
        verdicts = np.array([o.verdict for o in outcomes])
        ship, block = (verdicts == "ship").mean(), (verdicts == "block").mean()
        curves.setdefault((pairing, guard), []).append((truth[name], ship, block, len(outcomes)))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (pairing, guard), points in sorted(curves.items()):
        points.sort()
        x = [p[0] for p in points]
        label = f"{pairing}, guard {guard}"
        (line,) = ax.plot(x, [p[1] for p in points], marker="o", label=f"ship: {label}")
        ax.plot(x, [p[2] for p in points], ls="--", color=line.get_color(), alpha=0.6)
    reps = max(p[3] for points in curves.values() for p in points)
    ax.axvline(-MARGIN, color="grey", lw=0.8)
    ax.axhline(ALPHA, color="red", lw=0.8)
    ax.axhspan(0, ALPHA + 2 * math.sqrt(ALPHA * (1 - ALPHA) / reps), color="red", alpha=0.07)
    ax.set_xlabel("true Δ (candidate − baseline value)")
    ax.set_ylabel("share of repetitions (solid: ship, dashed: block)")
    ax.set_title(f"gate power curves ({estimator}, {reps} repetitions)")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7, loc="center right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _tails(outcomes: list[Outcome]) -> str:
    """Median tail ratio and largest unit share, and the share of repetitions flagged heavy."""
    tail = np.median([o.tail_ratio for o in outcomes])
    unit_share = np.median([o.unit_share for o in outcomes])
    heavy = np.mean([o.heavy for o in outcomes])
    return f"{tail:>7.1f}{unit_share:>7.3f}{heavy:>7.3f}"


def _spread(outcomes: list[Outcome]) -> str:
    """mean Δ̂ ± its Monte Carlo se, sd of Δ̂ and the median ŝe, as table cells."""
    delta = np.array([o.delta for o in outcomes])
    se = np.array([o.se for o in outcomes])
    sd = delta.std(ddof=1)
    return (
        f"{delta.mean():>+10.4f} ± {sd / math.sqrt(len(delta)):.4f}{sd:>8.4f}{np.median(se):>8.4f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=f"{QUICK.reps} repetitions")
    parser.add_argument("--reps", type=int, default=None, help=f"repetitions ({FULL.reps})")
    parser.add_argument(
        "--sessions", type=int, default=None, help=f"sessions per log ({FULL.sessions})"
    )
    parser.add_argument("--workers", type=int, default=2, help="worker processes (2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated logs")
    parser.add_argument(
        "--plot",
        default="out/gate_power.png",
        help="where to write the power curves (ship/block rate against the true Δ)",
    )
    parser.add_argument(
        "--estimator",
        choices=list(ESTIMATORS),
        default="dr_exact",
        help="per-episode values: " + "; ".join(f"{k}: {v[0]}" for k, v in ESTIMATORS.items()),
    )
    args = parser.parse_args()
    defaults = QUICK if args.quick else FULL
    reps = args.reps or defaults.reps
    sessions = args.sessions or defaults.sessions

    start = time.perf_counter()
    setup, weights = build_setup(verbose=True)
    missed = check_exact(setup)
    if args.estimator in ("dr_exact", "mdr_exact"):
        missed += check_exact_q(setup, args.seed)
    print(
        f"\n{reps} repetitions of {sessions} fresh logged sessions (logging mixture of "
        f"{', '.join(setup.world.checkpoint_names)}), {args.estimator} values, "
        f"{args.workers} workers ...",
        flush=True,
    )
    t0 = time.perf_counter()
    tasks = [(args.seed, rep, sessions) for rep in range(reps)]
    rows: dict[str, list[Outcome]] = {}
    init = (weights, args.estimator)
    with ProcessPoolExecutor(args.workers, initializer=_init_worker, initargs=init) as pool:
        for result in pool.map(one_repetition, tasks, chunksize=max(1, reps // (8 * args.workers))):
            for row, value in result.items():
                rows.setdefault(row, []).append(value)
    print(f"repetitions: {time.perf_counter() - t0:.0f}s")
    missed += report(rows, setup.true_delta, setup.slice_share, args.estimator)
    plot_power(rows, setup.true_delta, Path(args.plot), args.estimator)
    print(f"power curves: {args.plot}")
    print(f"\ntotal {time.perf_counter() - start:.0f}s")
    from peers import print_targets

    print_targets(missed)


if __name__ == "__main__":
    main()

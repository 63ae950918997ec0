"""The simulated coding assistant: users, contexts, a hidden acceptance model, and truth.

A session is an episode of decision moments. At each moment the assistant sees a context
(user features, slice labels, the kind of editing moment, the model's confidence, the
user's current fatigue and the session progress) and picks one of K = 4 actions:
stay silent, or show a short completion, a multi-line block or an edit proposal.

Hidden from the policy: per-user acceptance effects, the acceptance model itself, and the
consequences (persist/revert delays, follow-ups, tool errors). Rejected suggestions raise
fatigue, silence lowers it, and fatigue both lowers acceptance and makes users leave, so
the problem is sequential: showing whenever P(accept) > τ (the myopic rule) is not optimal.

The latent state of a session (session type z = (user, task), step t, fatigue f, context c)
is finite, so the value of any observation-based policy is computed exactly by backward
induction over t; :meth:`CodingAssistantWorld.monte_carlo_value` gives an independent
rollout estimate with its standard error.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from pipeline.config import RewardSpec, SimulateConfig
from pipeline.reward import reward_from_components

ACTIONS: tuple[str, ...] = ("silent", "short_completion", "block_completion", "edit_proposal")
LANGUAGES: tuple[str, ...] = ("python", "typescript", "go", "rust", "java")
WORKFLOWS: tuple[str, ...] = ("ide", "terminal", "code_review")
TASK_TYPES: tuple[str, ...] = ("autocomplete", "refactor", "bugfix", "test_writing")
CONTEXT_KINDS: tuple[str, ...] = (
    "line_end",
    "mid_line",
    "new_block",
    "comment",
    "test_file",
    "after_error",
)
USER_FEATURES: tuple[str, ...] = ("skill", "typing_speed", "codebase_size", "tenure")
LATENCY_PARTS: tuple[str, ...] = ("queue", "prefill", "decode", "network", "render")

FEATURE_NAMES: tuple[str, ...] = (
    USER_FEATURES
    + tuple(f"language={v}" for v in LANGUAGES)
    + tuple(f"workflow={v}" for v in WORKFLOWS)
    + tuple(f"task_type={v}" for v in TASK_TYPES)
    + tuple(f"context={v}" for v in CONTEXT_KINDS)
    + ("model_confidence", "fatigue", "progress")
)
N_ACTIONS = len(ACTIONS)
OBS_DIM = len(FEATURE_NAMES)


class DiscretePolicy(Protocol):
    """Anything that maps observations [N, OBS_DIM] to action probabilities [N, K]."""

    def action_probs(self, obs: np.ndarray) -> np.ndarray: ...


def _a(*rows: list[float]) -> np.ndarray:
    return np.array(rows, dtype=np.float64)


@dataclass(frozen=True)
class WorldParams:
    """The hidden structure of the world. Effects are on the logit of P(accept) and are
    given per shown action (columns: short_completion, block_completion, edit_proposal)."""

    base: np.ndarray = field(default_factory=lambda: np.array([-0.5, -1.2, -1.0]))
    user_coef: np.ndarray = field(  # rows: USER_FEATURES
        default_factory=lambda: _a(
            [0.20, -0.10, 0.35], [0.30, -0.20, 0.00], [-0.10, 0.25, 0.15], [0.10, 0.10, 0.20]
        )
    )
    language: np.ndarray = field(  # rows: LANGUAGES
        default_factory=lambda: _a(
            [0.25, 0.15, 0.00],
            [0.10, 0.20, -0.10],
            [0.00, -0.20, 0.10],
            [-0.35, -0.40, 0.25],
            [0.05, 0.30, -0.15],
        )
    )
    workflow: np.ndarray = field(  # rows: WORKFLOWS
        default_factory=lambda: _a([0.30, 0.20, -0.30], [-0.20, -0.60, 0.20], [-0.60, -0.40, 0.60])
    )
    task: np.ndarray = field(  # rows: TASK_TYPES
        default_factory=lambda: _a(
            [0.50, 0.00, -0.80], [-0.30, 0.00, 0.70], [-0.20, -0.40, 0.60], [0.00, 0.40, -0.20]
        )
    )
    kind: np.ndarray = field(  # rows: CONTEXT_KINDS
        default_factory=lambda: _a(
            [0.60, -0.30, -0.80],
            [-0.40, -1.20, -0.60],
            [-0.20, 0.90, -0.40],
            [-0.80, -0.60, -1.20],
            [0.00, 0.50, -0.20],
            [-0.60, -0.80, 1.10],
        )
    )
    confidence_levels: np.ndarray = field(default_factory=lambda: np.array([0.2, 0.5, 0.8]))
    confidence_probs: np.ndarray = field(default_factory=lambda: np.array([0.40, 0.35, 0.25]))
    confidence_coef: np.ndarray = field(default_factory=lambda: np.array([2.0, 2.5, 2.0]))
    kind_probs: np.ndarray = field(  # rows: TASK_TYPES, columns: CONTEXT_KINDS
        default_factory=lambda: _a(
            [0.35, 0.25, 0.20, 0.10, 0.05, 0.05],
            [0.15, 0.20, 0.25, 0.10, 0.05, 0.25],
            [0.10, 0.20, 0.10, 0.05, 0.10, 0.45],
            [0.15, 0.10, 0.25, 0.05, 0.40, 0.05],
        )
    )
    fatigue_levels: int = 4
    fatigue_coef: float = 0.45
    leave_base: float = 0.03
    leave_per_fatigue: float = 0.07
    persist_base: np.ndarray = field(default_factory=lambda: np.array([1.5, 0.6, 1.0]))
    persist_confidence_coef: float = 1.5
    persist_skill_coef: float = 0.3
    dissat_if_persisted: float = 0.04
    dissat_if_reverted: float = 0.35
    dissat_if_rejected_base: float = 0.02
    dissat_if_rejected_per_fatigue: float = 0.03
    tool_error_prob: np.ndarray = field(default_factory=lambda: np.array([0.005, 0.02, 0.05]))
    persist_delay_mean_s: float = 300.0
    revert_delay_mean_s: float = 240.0
    dissat_delay_mean_s: float = 90.0
    accept_delay_s: tuple[float, float] = (0.3, 4.0)
    reject_delay_s: tuple[float, float] = (0.5, 6.0)
    tool_error_delay_s: tuple[float, float] = (0.5, 3.0)
    step_gap_mean_s: float = 45.0
    # Log-normal latency per part: median ms for [silent, short, block, edit] and sigma.
    latency_median_ms: np.ndarray = field(
        default_factory=lambda: _a(
            [12.0, 15.0, 15.0, 18.0],
            [30.0, 40.0, 45.0, 55.0],
            [0.0, 60.0, 330.0, 450.0],
            [30.0, 35.0, 35.0, 35.0],
            [0.0, 8.0, 12.0, 20.0],
        )
    )
    latency_sigma: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.3, 0.35, 0.4, 0.3]))

    def expected_latency_s(self) -> np.ndarray:
        """E[total latency] in seconds per action: Σ_parts median·exp(σ²/2) / 1000."""
        return (self.latency_median_ms * np.exp(self.latency_sigma[:, None] ** 2 / 2)).sum(0) / 1e3


DEFAULT_PARAMS = WorldParams()


@dataclass(frozen=True)
class Population:
    """The users: observed features and slices, hidden effects, activity and task mix."""

    features: np.ndarray  # [U, 4] observed user features
    language: np.ndarray  # [U] index into LANGUAGES
    workflow: np.ndarray  # [U] index into WORKFLOWS
    task_probs: np.ndarray  # [U, 4] session task-type distribution
    activity: np.ndarray  # [U] probability that a session belongs to the user
    hidden: np.ndarray  # [U, 3] unobserved per-user logit effects

    @property
    def size(self) -> int:
        return len(self.language)


def sample_population(
    n_users: int, rng: np.random.Generator, hidden_scale: float, params: WorldParams
) -> Population:
    """Draw a user population; heavy-tailed activity, Dirichlet task mixes."""
    feats = rng.standard_normal((n_users, 4))
    feats[:, 3] = rng.uniform(0.0, 1.0, n_users)
    language = rng.choice(len(LANGUAGES), n_users, p=[0.35, 0.25, 0.15, 0.10, 0.15])
    workflow = rng.choice(len(WORKFLOWS), n_users, p=[0.6, 0.25, 0.15])
    task_probs = rng.dirichlet(np.full(len(TASK_TYPES), 2.0), n_users)
    activity = rng.lognormal(0.0, 0.8, n_users)
    activity /= activity.sum()
    hidden = rng.standard_normal((n_users, 3)) * hidden_scale
    return Population(np.round(feats, 4), language, workflow, task_probs, activity, hidden)


@dataclass(frozen=True)
class StepDraw:
    """One sampled decision outcome per session (all arrays have the batch's length)."""

    shown: np.ndarray
    accepted: np.ndarray
    persisted: np.ndarray  # the edit persisted (whenever it was observed)
    reverted: np.ndarray
    dissatisfied: np.ndarray
    tool_error: np.ndarray
    delays_s: dict[str, np.ndarray]  # outcome kind -> delay after the step (nan if none)
    latency_ms: np.ndarray  # [N, 5]
    components: dict[str, np.ndarray]  # reward components within the persistence window
    reward: np.ndarray
    next_fatigue: np.ndarray
    leaves: np.ndarray  # the user ends the session after this step


@dataclass(frozen=True)
class RolloutStep:
    """Step ``t`` of the sessions ``sessions`` that are still active."""

    t: int
    sessions: np.ndarray
    fatigue: np.ndarray
    contexts: np.ndarray
    obs: np.ndarray
    probs: np.ndarray
    actions: np.ndarray
    draw: StepDraw
    terminal: np.ndarray


class CodingAssistantWorld:
    """The world with its hidden truth; see the module docstring."""

    def __init__(
        self,
        config: SimulateConfig | None = None,
        reward: RewardSpec | None = None,
        params: WorldParams = DEFAULT_PARAMS,
    ) -> None:
        self.config = config or SimulateConfig()
        self.reward_spec = reward or RewardSpec()
        self.params = params
        self.horizon = self.config.max_steps
        rng = np.random.default_rng([self.config.seed, 1])
        self.population = sample_population(
            self.config.users, rng, self.config.hidden_effect_scale, params
        )
        p = params
        self.n_contexts = len(CONTEXT_KINDS) * len(p.confidence_levels)
        self.context_kind = np.repeat(np.arange(len(CONTEXT_KINDS)), len(p.confidence_levels))
        self.context_conf = np.tile(np.arange(len(p.confidence_levels)), len(CONTEXT_KINDS))
        self.checkpoints = [
            LoggingPolicy.for_checkpoint(i, self.config.checkpoints, self)
            for i in range(self.config.checkpoints)
        ]
        if self.config.deployed is not None:
            from pipeline.simulate.deployment import load_deployed

            c = self.config
            self.checkpoints = [load_deployed(c.deployed, c.deployed_name, c.exploration)]
        elif self.config.round > 0:
            self.checkpoints = self.checkpoints[-1:]  # after round 0 only the latest serves

    # ---- structure -------------------------------------------------------------------
    @property
    def checkpoint_names(self) -> list[str]:
        return [c.name for c in self.checkpoints]

    def session_types(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All (user, task) pairs with their probability w_z = activity_u · P(task | u)."""
        pop = self.population
        users = np.repeat(np.arange(pop.size), len(TASK_TYPES))
        tasks = np.tile(np.arange(len(TASK_TYPES)), pop.size)
        weights = pop.activity[users] * pop.task_probs[users, tasks]
        return users, tasks, weights

    def context_probs(self, tasks: np.ndarray) -> np.ndarray:
        """P(context | task) over the kind × confidence grid, shape [N, n_contexts]."""
        p = self.params
        kind = p.kind_probs[tasks][:, self.context_kind]
        return kind * p.confidence_probs[self.context_conf][None, :]

    def observe(
        self,
        users: np.ndarray,
        tasks: np.ndarray,
        steps: np.ndarray,
        fatigue: np.ndarray,
        contexts: np.ndarray,
    ) -> np.ndarray:
        """The observation vector of FEATURE_NAMES, float32 [N, OBS_DIM]."""
        pop, p = self.population, self.params
        n = len(users)
        obs = np.zeros((n, OBS_DIM), dtype=np.float32)
        obs[:, 0:4] = pop.features[users]
        o = 4
        obs[np.arange(n), o + pop.language[users]] = 1.0
        o += len(LANGUAGES)
        obs[np.arange(n), o + pop.workflow[users]] = 1.0
        o += len(WORKFLOWS)
        obs[np.arange(n), o + tasks] = 1.0
        o += len(TASK_TYPES)
        obs[np.arange(n), o + self.context_kind[contexts]] = 1.0
        o += len(CONTEXT_KINDS)
        obs[:, o] = p.confidence_levels[self.context_conf[contexts]]
        obs[:, o + 1] = fatigue / (p.fatigue_levels - 1)
        obs[:, o + 2] = steps / max(self.horizon - 1, 1)
        return obs

    # ---- hidden model ----------------------------------------------------------------
    def accept_logits(
        self, users: np.ndarray, tasks: np.ndarray, fatigue: np.ndarray, contexts: np.ndarray
    ) -> np.ndarray:
        """Logit of P(accept | shown action) for the three shown actions, [N, 3]."""
        pop, p = self.population, self.params
        conf = p.confidence_levels[self.context_conf[contexts]]
        return (
            p.base[None, :]
            + pop.features[users] @ p.user_coef
            + p.language[pop.language[users]]
            + p.workflow[pop.workflow[users]]
            + p.task[tasks]
            + p.kind[self.context_kind[contexts]]
            + p.confidence_coef[None, :] * (conf[:, None] - 0.5)
            + pop.hidden[users]
            - p.fatigue_coef * fatigue[:, None]
        )

    def accept_probs(self, users, tasks, fatigue, contexts) -> np.ndarray:
        """P(accept | shown action), [N, 3]."""
        return _sigmoid(self.accept_logits(users, tasks, fatigue, contexts))

    def persist_probs(self, users: np.ndarray, contexts: np.ndarray) -> np.ndarray:
        """P(persist | accepted, action), [N, 3]; the complement is a revert."""
        p = self.params
        conf = p.confidence_levels[self.context_conf[contexts]]
        logit = (
            p.persist_base[None, :]
            + p.persist_confidence_coef * (conf[:, None] - 0.5)
            + p.persist_skill_coef * self.population.features[users, 0:1]
        )
        return _sigmoid(logit)

    def leave_prob(self, fatigue: np.ndarray) -> np.ndarray:
        """P(session ends after a step | fatigue after it)."""
        return self.params.leave_base + self.params.leave_per_fatigue * fatigue

    def expected_components(self, users, tasks, fatigue, contexts) -> dict[str, np.ndarray]:
        """E[reward component | state, action] within the persistence window, each [N, K]."""
        p, w = self.params, self.reward_spec.persistence_window_s
        n = len(users)
        acc = self.accept_probs(users, tasks, fatigue, contexts)
        per = self.persist_probs(users, contexts)
        f_p = 1.0 - np.exp(-w / p.persist_delay_mean_s)
        f_r = 1.0 - np.exp(-w / p.revert_delay_mean_s)
        f_d = 1.0 - np.exp(-w / p.dissat_delay_mean_s)
        dis_rej = p.dissat_if_rejected_base + p.dissat_if_rejected_per_fatigue * fatigue[:, None]
        dis = acc * (per * p.dissat_if_persisted + (1 - per) * p.dissat_if_reverted)
        dis = dis + (1 - acc) * dis_rej
        shown_only = {
            "shown": np.ones((n, 3)),
            "accepted": acc,
            "persisted": acc * per * f_p,
            "reverted": acc * (1 - per) * f_r,
            "dissatisfied_followup": dis * f_d,
            "tool_error": acc * p.tool_error_prob[None, :],
            "latency_s": np.broadcast_to(p.expected_latency_s()[1:], (n, 3)),
        }
        return {k: np.concatenate([np.zeros((n, 1)), v], axis=1) for k, v in shown_only.items()}

    def expected_reward(self, users, tasks, fatigue, contexts) -> np.ndarray:
        """r̄(z, f, c, a) = E[R | state, action], [N, K]."""
        comps = self.expected_components(users, tasks, fatigue, contexts)
        return reward_from_components(self.reward_spec, comps)

    def fatigue_transition(self, users, tasks, fatigue, contexts) -> np.ndarray:
        """P(f' | state, action), shape [N, K, F]: rejection +1, silence −1, accept unchanged."""
        p = self.params
        n, top = len(users), p.fatigue_levels - 1
        acc = self.accept_probs(users, tasks, fatigue, contexts)
        out = np.zeros((n, N_ACTIONS, p.fatigue_levels))
        rows = np.arange(n)
        out[rows, 0, np.maximum(fatigue - 1, 0)] = 1.0
        for a in range(1, N_ACTIONS):
            out[rows, a, fatigue] += acc[:, a - 1]
            out[rows, a, np.minimum(fatigue + 1, top)] += 1 - acc[:, a - 1]
        return out

    # ---- sampling ----------------------------------------------------------------------
    def sample_initial(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw (user, task) for n new sessions."""
        pop = self.population
        users = rng.choice(pop.size, n, p=pop.activity)
        u = rng.random(n)
        tasks = (u[:, None] > np.cumsum(pop.task_probs[users], axis=1)).sum(1)
        return users, np.minimum(tasks, len(TASK_TYPES) - 1)

    def sample_contexts(self, tasks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Draw the context of the next decision moment for each session."""
        probs = self.context_probs(tasks)
        u = rng.random(len(tasks))
        idx = (u[:, None] > np.cumsum(probs, axis=1)).sum(1)
        return np.minimum(idx, self.n_contexts - 1)

    def sample_step(
        self,
        users: np.ndarray,
        tasks: np.ndarray,
        fatigue: np.ndarray,
        contexts: np.ndarray,
        actions: np.ndarray,
        rng: np.random.Generator,
    ) -> StepDraw:
        """Sample what happens after each session's action (vectorised over sessions)."""
        p, w = self.params, self.reward_spec.persistence_window_s
        n = len(users)
        shown = actions > 0
        col = np.clip(actions - 1, 0, 2)
        rows = np.arange(n)
        acc_p = self.accept_probs(users, tasks, fatigue, contexts)[rows, col]
        per_p = self.persist_probs(users, contexts)[rows, col]
        u = rng.random((n, 6))
        accepted = shown & (u[:, 0] < acc_p)
        persisted = accepted & (u[:, 1] < per_p)
        reverted = accepted & ~persisted
        dis_p = np.where(
            persisted,
            p.dissat_if_persisted,
            np.where(
                reverted,
                p.dissat_if_reverted,
                p.dissat_if_rejected_base + p.dissat_if_rejected_per_fatigue * fatigue,
            ),
        )
        dissatisfied = shown & (u[:, 2] < dis_p)
        tool_error = accepted & (u[:, 3] < p.tool_error_prob[col])
        expo = rng.standard_exponential((n, 3))
        unif = rng.random((n, 3))
        nan = np.full(n, np.nan)

        def uniform(bounds: tuple[float, float], x: np.ndarray) -> np.ndarray:
            return bounds[0] + (bounds[1] - bounds[0]) * x

        delays = {
            "accepted": np.where(accepted, uniform(p.accept_delay_s, unif[:, 0]), nan),
            "rejected": np.where(shown & ~accepted, uniform(p.reject_delay_s, unif[:, 0]), nan),
            "persisted": np.where(persisted, p.persist_delay_mean_s * expo[:, 0], nan),
            "reverted": np.where(reverted, p.revert_delay_mean_s * expo[:, 0], nan),
            "dissatisfied_followup": np.where(
                dissatisfied, p.dissat_delay_mean_s * expo[:, 1], nan
            ),
            "tool_error": np.where(tool_error, uniform(p.tool_error_delay_s, unif[:, 1]), nan),
        }
        z = rng.standard_normal((n, len(LATENCY_PARTS)))
        median = p.latency_median_ms[:, actions].T
        latency = np.round(median * np.exp(p.latency_sigma[None, :] * z), 3)
        within = {k: (d <= w) for k, d in delays.items()}  # nan compares False
        components = {
            "shown": shown.astype(np.float64),
            "accepted": within["accepted"].astype(np.float64),
            "persisted": within["persisted"].astype(np.float64),
            "reverted": within["reverted"].astype(np.float64),
            "dissatisfied_followup": within["dissatisfied_followup"].astype(np.float64),
            "tool_error": within["tool_error"].astype(np.float64),
            "latency_s": np.where(shown, latency.sum(1) / 1e3, 0.0),
        }
        top = p.fatigue_levels - 1
        next_fatigue = np.where(
            ~shown,
            np.maximum(fatigue - 1, 0),
            np.where(accepted, fatigue, np.minimum(fatigue + 1, top)),
        )
        leaves = u[:, 4] < self.leave_prob(next_fatigue)
        return StepDraw(
            shown=shown,
            accepted=accepted,
            persisted=persisted,
            reverted=reverted,
            dissatisfied=dissatisfied,
            tool_error=tool_error,
            delays_s=delays,
            latency_ms=latency,
            components=components,
            reward=np.asarray(reward_from_components(self.reward_spec, components)),
            next_fatigue=next_fatigue,
            leaves=leaves,
        )

    # ---- ground truth -------------------------------------------------------------------
    def _backward(
        self, policies: Sequence[DiscretePolicy | None], gamma: float, chunk: int = 4096
    ) -> tuple[np.ndarray, np.ndarray]:
        """Backward induction over t for every session type and every policy at once.

        Returns V_0 [P, Z, F, M] and the greedy actions of Q* [H, Z, F, M]. A policy of None
        means the Bellman optimality backup: the optimum over observation-based policies,
        since the observation identifies the user and so can implement any per-type rule.
        """
        users_all, tasks_all, _ = self.session_types()
        nz, nf, nm = len(users_all), self.params.fatigue_levels, self.n_contexts
        v0 = np.zeros((len(policies), nz, nf, nm))
        greedy = np.zeros((self.horizon, nz, nf, nm), dtype=np.int8)
        for start in range(0, nz, chunk):
            sl = slice(start, start + chunk)
            v0[:, sl], greedy[:, sl] = self._backward_chunk(
                users_all[sl], tasks_all[sl], policies, gamma
            )
        return v0, greedy

    def state_grid(self, n_types: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Session type z, fatigue f and context c of every latent state s = (z·F + f)·M + c
        of ``n_types`` session types, in that order: three [n_types·F·M] index arrays."""
        nf, nm = self.params.fatigue_levels, self.n_contexts
        grid_z = np.repeat(np.arange(n_types), nf * nm)
        grid_f = np.tile(np.repeat(np.arange(nf), nm), n_types)
        grid_c = np.tile(np.arange(nm), n_types * nf)
        return grid_z, grid_f, grid_c

    def _backward_chunk(self, users, tasks, policies, gamma) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        nz, nf, nm = len(users), p.fatigue_levels, self.n_contexts
        grid_z, grid_f, grid_c = self.state_grid(nz)
        u, k = users[grid_z], tasks[grid_z]
        r = self.expected_reward(u, k, grid_f, grid_c)  # [S, K]
        pf = self.fatigue_transition(u, k, grid_f, grid_c)  # [S, K, F]
        cont = pf * (1.0 - self.leave_prob(np.arange(nf)))[None, None, :]
        pc = self.context_probs(tasks)  # [nz, M]
        v_next = np.zeros((len(policies), nz, nf, nm))
        greedy = np.zeros((self.horizon, nz, nf, nm), dtype=np.int8)
        for t in range(self.horizon - 1, -1, -1):
            obs = None
            for i, policy in enumerate(policies):
                q = r
                if t < self.horizon - 1:
                    ev = np.einsum("zfm,zm->zf", v_next[i], pc)  # E_c' V_{t+1}(f', c')
                    q = r + gamma * np.einsum("skf,sf->sk", cont, ev[grid_z])
                if policy is None:
                    greedy[t] = q.argmax(axis=1).reshape(nz, nf, nm)
                    v = q.max(axis=1)
                else:
                    if obs is None:
                        obs = self.observe(u, k, np.full(len(u), t), grid_f, grid_c)
                    probs = np.asarray(policy.action_probs(obs), dtype=np.float64)
                    v = (probs * q).sum(axis=1)
                v_next[i] = v.reshape(nz, nf, nm)
        return v_next, greedy

    def decode_observation(self, obs: np.ndarray) -> tuple[np.ndarray, ...]:
        """Recover (user, task, step, fatigue, context) from observations of this world.

        Users are identified by their (unique, continuous) observed features, which is why
        the optimum over observation-based policies equals the per-session-type optimum.
        """
        obs = np.asarray(obs, dtype=np.float32)
        if not hasattr(self, "_user_index"):
            feats = self.population.features.astype(np.float32)
            self._user_index = {row.tobytes(): i for i, row in enumerate(feats)}
        try:
            users = np.array([self._user_index[row.tobytes()] for row in obs[:, 0:4]])
        except KeyError as exc:
            raise ValueError("observation of a user not in this world's population") from exc
        o = 4 + len(LANGUAGES) + len(WORKFLOWS)
        tasks = obs[:, o : o + len(TASK_TYPES)].argmax(1)
        o += len(TASK_TYPES)
        kinds = obs[:, o : o + len(CONTEXT_KINDS)].argmax(1)
        o += len(CONTEXT_KINDS)
        levels = self.params.confidence_levels.astype(np.float32)
        conf = np.abs(obs[:, o : o + 1] - levels[None, :]).argmin(1)
        fatigue = np.rint(obs[:, o + 1] * (self.params.fatigue_levels - 1)).astype(np.int64)
        steps = np.rint(obs[:, o + 2] * max(self.horizon - 1, 1)).astype(np.int64)
        contexts = kinds * len(levels) + conf
        return users, tasks, steps, fatigue, contexts

    def optimal_policy(self, gamma: float | None = None) -> TabularPolicy:
        """The optimal policy (greedy in Q*), usable on any observation of this world."""
        g = self.config.gamma if gamma is None else gamma
        return TabularPolicy(self, self._backward([None], g)[1])

    def hidden_blind_optimal_policy(self, gamma: float | None = None) -> TabularPolicy:
        """The policy optimal for the population-mean acceptance model (per-user hidden effects
        set to zero), acting in this world: the optimum a learner can reach without
        identifying each user's unobserved taste."""
        blind_cfg = self.config.model_copy(update={"hidden_effect_scale": 0.0})
        blind = CodingAssistantWorld(blind_cfg, self.reward_spec, self.params)
        return TabularPolicy(self, blind.optimal_policy(gamma).table)

    def true_values(
        self, policies: Sequence[DiscretePolicy | None], gamma: float | None = None
    ) -> list[float]:
        """Exact J(π) = E_z E_c V^π_0(z, f=0, c) of several policies in one pass (None: J*)."""
        g = self.config.gamma if gamma is None else gamma
        v0, _ = self._backward(list(policies), g)
        _, tasks, weights = self.session_types()
        start = (v0[:, :, 0, :] * self.context_probs(tasks)[None]).sum(axis=2)  # [P, Z]
        return [float(x) for x in start @ weights]

    def true_component_values(
        self, policies: Sequence[DiscretePolicy], gamma: float | None = None
    ) -> list[dict[str, float]]:
        """Exact J_k(π) = E_π[Σ_t γ^t c_k,t] of every reward component k (shown, accepted,
        persisted, reverted, dissatisfied follow-ups, tool errors, latency), per policy: the
        backward induction of :meth:`true_values` with each component's expectation within the
        persistence window (:meth:`expected_components`) as the reward, all components at once.
        The guardrails' truth, beside the value's."""
        g = self.config.gamma if gamma is None else gamma
        users_all, tasks_all, weights = self.session_types()
        nz, nf, nm = len(users_all), self.params.fatigue_levels, self.n_contexts
        grid_z, grid_f, grid_c = self.state_grid(nz)
        u, k = users_all[grid_z], tasks_all[grid_z]
        comps = self.expected_components(u, k, grid_f, grid_c)
        names = list(comps)
        r = np.stack([comps[n] for n in names], axis=2)  # [S, K, R]
        cont = self.fatigue_transition(u, k, grid_f, grid_c)
        cont = cont * (1.0 - self.leave_prob(np.arange(nf)))[None, None, :]  # [S, K, F]
        pc = self.context_probs(tasks_all)  # [Z, M]
        v_next = np.zeros((len(policies), nz, nf, nm, len(names)))
        for t in range(self.horizon - 1, -1, -1):
            obs = self.observe(u, k, np.full(len(u), t), grid_f, grid_c)
            for i, policy in enumerate(policies):
                q = r
                if t < self.horizon - 1:
                    ev = np.einsum("zfmr,zm->zfr", v_next[i], pc)
                    q = r + g * np.einsum("skf,sfr->skr", cont, ev[grid_z])
                probs = np.asarray(policy.action_probs(obs), dtype=np.float64)
                v_next[i] = np.einsum("sk,skr->sr", probs, q).reshape(nz, nf, nm, len(names))
        start = np.einsum("pzmr,zm->pzr", v_next[:, :, 0], pc)  # f = 0 at the first step
        values = np.einsum("pzr,z->pr", start, weights)
        return [dict(zip(names, (float(x) for x in row), strict=True)) for row in values]

    def true_value(self, policy: DiscretePolicy, gamma: float | None = None) -> float:
        """Exact expected discounted return J(π) of an observation-based policy."""
        return self.true_values([policy], gamma)[0]

    def optimal_value(self, gamma: float | None = None) -> float:
        """Exact optimal value J* by backward induction with the max backup."""
        return self.true_values([None], gamma)[0]

    def roll_out(
        self,
        users: np.ndarray,
        tasks: np.ndarray,
        action_probs: Callable[[np.ndarray, np.ndarray], np.ndarray],
        rng: np.random.Generator,
    ) -> Iterator[RolloutStep]:
        """Run sessions in lock-step, yielding each step of the sessions still active.

        ``action_probs(session_indices, obs)`` gives the behaviour distribution; a session
        ends when the user leaves or at the horizon (then ``terminal`` is set).
        """
        n = len(users)
        fatigue = np.zeros(n, dtype=np.int64)
        alive = np.ones(n, dtype=bool)
        for t in range(self.horizon):
            idx = np.flatnonzero(alive)
            if len(idx) == 0:
                return
            ctx = self.sample_contexts(tasks[idx], rng)
            obs = self.observe(users[idx], tasks[idx], np.full(len(idx), t), fatigue[idx], ctx)
            probs = np.asarray(action_probs(idx, obs), dtype=np.float64)
            actions = sample_actions(probs, rng)
            draw = self.sample_step(users[idx], tasks[idx], fatigue[idx], ctx, actions, rng)
            terminal = draw.leaves | (t == self.horizon - 1)
            yield RolloutStep(t, idx, fatigue[idx].copy(), ctx, obs, probs, actions, draw, terminal)
            fatigue[idx] = draw.next_fatigue
            alive[idx] = ~terminal

    def monte_carlo_value(
        self,
        policy: DiscretePolicy,
        n_sessions: int,
        seed: int = 0,
        gamma: float | None = None,
    ) -> tuple[float, float]:
        """Mean discounted return of n sampled sessions and its standard error."""
        g = self.config.gamma if gamma is None else gamma
        rng = np.random.default_rng([seed, 7])
        users, tasks = self.sample_initial(n_sessions, rng)
        returns = np.zeros(n_sessions)
        for step in self.roll_out(users, tasks, lambda _idx, obs: policy.action_probs(obs), rng):
            returns[step.sessions] += g**step.t * step.draw.reward
        return float(returns.mean()), float(returns.std(ddof=1) / np.sqrt(n_sessions))


@dataclass(frozen=True)
class TabularPolicy:
    """A deterministic policy given as an action table over the world's latent states."""

    world: CodingAssistantWorld
    table: np.ndarray  # [H, Z, F, M] action index, Z = user * len(TASK_TYPES) + task

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        users, tasks, steps, fatigue, contexts = self.world.decode_observation(obs)
        z = users * len(TASK_TYPES) + tasks
        actions = self.table[steps, z, fatigue, contexts]
        probs = np.zeros((len(obs), N_ACTIONS))
        probs[np.arange(len(obs)), actions] = 1.0
        return probs


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def sample_actions(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One categorical draw per row of ``probs`` (inverse CDF, one uniform per row)."""
    probs = np.asarray(probs, dtype=np.float64)
    u = rng.random(len(probs))
    idx = (u[:, None] > np.cumsum(probs, axis=1)).sum(1)
    return np.minimum(idx, probs.shape[1] - 1)


def softmax(scores: np.ndarray) -> np.ndarray:
    z = scores - scores.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


@dataclass(frozen=True)
class LoggingPolicy:
    """A deployed checkpoint: softmax over a scoring model, π(a|x) ∝ exp(s(x, a) / T).

    s(x, 0) = 0 and s(x, a) = κ·(σ(x·Ŵ_a + b̂_a) − τ̂) for shown actions: a learned estimate
    of P(accept) from the observation, less a threshold. Later checkpoints have better
    estimates (less coefficient noise, some fatigue awareness) and less exploration.
    """

    name: str
    weights: np.ndarray  # [OBS_DIM, 3]
    bias: np.ndarray  # [3]
    threshold: float
    scale: float
    temperature: float

    def scores(self, obs: np.ndarray) -> np.ndarray:
        shown = self.scale * (
            _sigmoid(obs.astype(np.float64) @ self.weights + self.bias) - self.threshold
        )
        return np.concatenate([np.zeros((len(obs), 1)), shown], axis=1)

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        return softmax(self.scores(obs) / self.temperature)

    @staticmethod
    def for_checkpoint(index: int, count: int, world: CodingAssistantWorld) -> LoggingPolicy:
        """Checkpoint ``index`` of ``count``: estimate quality improves with the index."""
        w_true, b_true = observable_logit_coefficients(world.params, world.horizon)
        quality = (index + 1) / count
        rng = np.random.default_rng([world.config.seed, 11, index])
        noise = 0.45 * (1.0 - quality) + 0.1
        weights = w_true + noise * rng.standard_normal(w_true.shape)
        fatigue_row = FEATURE_NAMES.index("fatigue")
        weights[fatigue_row] = w_true[fatigue_row] * (quality - 1.0 / count)
        bias = b_true + noise * rng.standard_normal(3)
        temperature = world.config.temperature * (1.6 - 0.8 * quality)
        return LoggingPolicy(
            name=f"assist-v{index + 1}",
            weights=weights,
            bias=bias,
            threshold=world.reward_spec.tau,
            scale=8.0,
            temperature=temperature,
        )


def observable_logit_coefficients(
    params: WorldParams, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """The acceptance logit as a linear function of the observation: (W [OBS_DIM, 3], b [3]).

    Exact for the population mean (hidden per-user effects are zero-mean and unobservable).
    """
    w = np.zeros((OBS_DIM, 3))
    o = 0
    w[o : o + 4] = params.user_coef
    o += 4
    for table in (params.language, params.workflow, params.task, params.kind):
        w[o : o + len(table)] = table
        o += len(table)
    w[o] = params.confidence_coef
    w[o + 1] = -params.fatigue_coef * (params.fatigue_levels - 1)
    b = params.base - 0.5 * params.confidence_coef
    return w, b

"""Gymnasium classic-control benchmark datasets with exact behaviour propensities, D4RL-style.

``CartPole-v1`` (2 discrete actions) and ``Pendulum-v1`` (torque in [-2, 2]) are logged at four
behaviour levels, as in D4RL (Fu et al. 2020, arXiv:2004.07219): ``random``, ``medium`` (a
deliberately sub-optimal controller with a little exploration noise), ``expert`` (a hand-built
controller with a little noise) and ``mixed`` (like D4RL's medium-replay: episodes of a sequence
of policies improving from random to medium). As in D4RL, medium is a mediocre policy, not a
noisy expert, so behaviour cloning recovers a mediocre policy. Every behaviour is an
epsilon-mixture of a uniform action with the level's controller (discrete) or with a
tanh-squashed Gaussian around the controller's torque (continuous), so the probability or
density of each logged action is known exactly. Uniform-action probability per level (see
``EPSILON``): CartPole 1 / 0.15 / 0.03, Pendulum 1 / 0.1 / 0 with pre-squash σ = 0.3. Scores are
normalised as in D4RL: 100 · (R - R_random) / (R_expert - R_random).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache, partial

import gymnasium as gym
import numpy as np

from models.offline.data import ActionSpace, Transitions

CARTPOLE = "CartPole-v1"
PENDULUM = "Pendulum-v1"
ENV_IDS = (CARTPOLE, PENDULUM)
LEVELS = ("random", "medium", "expert", "mixed")
GAMMA = 0.99
MAX_TORQUE = 2.0
ACTION_SPACES = {
    CARTPOLE: ActionSpace("discrete", n=2),
    PENDULUM: ActionSpace("continuous", dim=1, low=(-MAX_TORQUE,), high=(MAX_TORQUE,)),
}
EPSILON = {
    CARTPOLE: {"random": 1.0, "medium": 0.15, "expert": 0.03},
    PENDULUM: {"random": 1.0, "medium": 0.1, "expert": 0.0},
}
"""Probability of a uniform action per level; ``mixed`` moves linearly from random to medium."""
PENDULUM_SIGMA = 0.3
"""Standard deviation of the pre-squash Gaussian around the controller's torque."""
PENDULUM_MU_CLIP = 0.99
"""A saturated torque ±2 has no finite pre-squash mean; aim at ±2·0.99 instead."""

_CARTPOLE_GAINS = np.array([1.0, 1.6, 18.0, 3.0])
_MEDIUM_LEAN = 0.03
_SWING_UP_GAIN = 2.0
_MEDIUM_SWING_UP_GAIN = 0.007
_BALANCE_GAINS = np.array([10.0, 2.0])
_BALANCE_COS = 0.9
_MAX_WAVE = 32
_REFERENCE_EPISODES = 100
_REFERENCE_SEED = 20_240_401

Act = Callable[[np.ndarray], np.ndarray]
Controller = Callable[[np.ndarray], np.ndarray]
Behave = Callable[[np.ndarray], tuple[np.ndarray, dict[str, np.ndarray]]]


def cartpole_expert(obs: np.ndarray) -> np.ndarray:
    """Action [B] for obs [B, 4] = (x, ẋ, θ, θ̇): push right (1) when k·obs > 0, a bang-bang
    linear state feedback with hand-tuned gains k = (1, 1.6, 18, 3) of the sign pattern LQR gives
    at upright. It holds the pole and the cart for the whole 500 steps, also with a few percent
    of random actions."""
    return (obs @ _CARTPOLE_GAINS > 0).astype(np.int64)


def cartpole_medium(obs: np.ndarray) -> np.ndarray:
    """Action [B] for obs [B, 4]: the expert's pole gains about a 0.03 rad lean, blind to the
    cart, push right when 18 (θ - 0.03) + 3θ̇ > 0. Holding the pole leaned needs a steady push,
    so the cart accelerates off the track after about 240 steps (normalised score about 45)."""
    lean = _CARTPOLE_GAINS[2] * _MEDIUM_LEAN
    return (obs[:, 2:] @ _CARTPOLE_GAINS[2:] > lean).astype(np.int64)


def _pendulum_energy_control(obs: np.ndarray, swing_up_gain: float) -> np.ndarray:
    """Torque [B] for obs [B, 3] = (cos θ, sin θ, θ̇), θ = 0 upright.

    Gymnasium's pendulum obeys θ̈ = 15 sin θ + 3u, so E = θ̇²/2 + 15 (cos θ - 1) is its energy
    relative to resting upright and dE/dt = 3uθ̇. Swing-up is energy shaping u = -k E θ̇
    (Åström & Furuta 2000, "Swinging up a pendulum by energy control"), which drives E to 0;
    once cos θ > 0.9 a PD law u = -(10θ + 2θ̇) balances it. Both saturate at ±2."""
    cos, sin, omega = obs[:, 0], obs[:, 1], obs[:, 2]
    theta = np.arctan2(sin, cos)
    energy = 0.5 * omega**2 + 15.0 * (cos - 1.0)
    swing_up = -swing_up_gain * energy * omega
    balance = -(_BALANCE_GAINS[0] * theta + _BALANCE_GAINS[1] * omega)
    return np.clip(np.where(cos > _BALANCE_COS, balance, swing_up), -MAX_TORQUE, MAX_TORQUE)


def pendulum_expert(obs: np.ndarray) -> np.ndarray:
    """Torque [B] for obs [B, 3]: energy-shaping swing-up with k = 2, then PD balance."""
    return _pendulum_energy_control(obs, _SWING_UP_GAIN)


def pendulum_medium(obs: np.ndarray) -> np.ndarray:
    """Torque [B] for obs [B, 3]: the expert's law with swing-up gain k = 0.007 instead of 2,
    which pumps so slowly that much of each episode is spent swinging up (normalised score about
    50)."""
    return _pendulum_energy_control(obs, _MEDIUM_SWING_UP_GAIN)


CONTROLLERS: dict[str, dict[str, Controller]] = {
    CARTPOLE: {"medium": cartpole_medium, "expert": cartpole_expert},
    PENDULUM: {"medium": pendulum_medium, "expert": pendulum_expert},
}
"""Noise-free action [B] of obs [B, D] per env and controller."""


def behaviour_controller(env_id: str, level: str) -> Controller:
    """The controller that ``level`` mixes with uniform actions: the expert's for ``expert``,
    the medium one otherwise (``random`` gives it weight 0, ``mixed`` moves towards it)."""
    return CONTROLLERS[env_id]["expert" if level == "expert" else "medium"]


def discrete_behaviour_probs(controller_action: np.ndarray, epsilon: float, n: int) -> np.ndarray:
    """π_b(a|s) = ε/n + (1 - ε)·1[a = controller(s)], as [B, n]."""
    probs = np.full((controller_action.size, n), epsilon / n)
    probs[np.arange(controller_action.size), controller_action] += 1.0 - epsilon
    return probs


def pre_squash_mean(torque: np.ndarray) -> np.ndarray:
    """μ(s) = atanh(clip(u/2, ±0.99)): the pre-squash mean whose squashed value is torque u."""
    return np.arctanh(np.clip(torque / MAX_TORQUE, -PENDULUM_MU_CLIP, PENDULUM_MU_CLIP))


def squashed_gaussian_density(
    action: np.ndarray, mu: np.ndarray, sigma: float, high: float = MAX_TORQUE
) -> np.ndarray:
    """Density of a = high·tanh(z), z ~ N(μ, σ²), by change of variables:
    N(atanh(a/high); μ, σ) / |da/dz| with |da/dz| = high·(1 - (a/high)²). At a = ±high it is 0,
    the limit, since the Gaussian tail falls faster than the Jacobian."""
    y = np.asarray(action, dtype=np.float64) / high
    inside = np.abs(y) < 1.0
    y = np.where(inside, y, 0.0)
    z = np.arctanh(y)
    log_normal = -0.5 * ((z - mu) / sigma) ** 2 - np.log(sigma * np.sqrt(2.0 * np.pi))
    return np.where(inside, np.exp(log_normal) / (high * (1.0 - y**2)), 0.0)


def continuous_behaviour_density(
    action: np.ndarray, mu: np.ndarray, epsilon: float, sigma: float, high: float = MAX_TORQUE
) -> np.ndarray:
    """π_b(a|s) = ε / (2·high) + (1 - ε)·squashed-Gaussian(a; μ(s), σ)."""
    squashed = squashed_gaussian_density(action, mu, sigma, high)
    return epsilon / (2.0 * high) + (1.0 - epsilon) * squashed


def sample_behaviour(
    env_id: str,
    controller: Controller,
    epsilon: float,
    obs: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Draw one action per row of obs [B, D] from the ε-mixture of uniform and ``controller``;
    return it with its ``propensity`` (the probability or density of the drawn action) and, for
    discrete actions, ``action_probs``."""
    batch = len(obs)
    if env_id == CARTPOLE:
        probs = discrete_behaviour_probs(controller(obs), epsilon, 2)
        action = (rng.random((batch, 1)) >= probs.cumsum(axis=1)[:, :-1]).sum(axis=1)
        return action, {"propensity": probs[np.arange(batch), action], "action_probs": probs}
    mu = pre_squash_mean(controller(obs))
    squashed = MAX_TORQUE * np.tanh(mu + PENDULUM_SIGMA * rng.standard_normal(batch))
    uniform = rng.uniform(-MAX_TORQUE, MAX_TORQUE, batch)
    action = np.where(rng.random(batch) < epsilon, uniform, squashed).astype(np.float32)
    density = continuous_behaviour_density(action, mu, epsilon, PENDULUM_SIGMA)
    return action[:, None], {"propensity": density}


def _checked(env_id: str) -> str:
    """``env_id`` if it is one of the benchmark environments."""
    if env_id not in ENV_IDS:
        raise ValueError(f"env_id must be one of {ENV_IDS}, got {env_id!r}")
    return env_id


def _rollout(envs: list[gym.Env], seeds: np.ndarray, behave: Behave) -> dict[str, np.ndarray]:
    """One episode in each ``envs[i]`` reset with ``seeds[i]``, all stepped in lockstep with one
    ``behave`` call per step on the active observations. Rows come back sorted by (slot, step)."""
    obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds, strict=True)])
    active = np.arange(len(envs))
    steps: list[dict[str, np.ndarray]] = []
    while active.size:
        action, extra = behave(obs[active])
        next_obs = np.empty_like(obs[active])
        reward = np.empty(active.size, dtype=np.float32)
        terminated = np.empty(active.size, dtype=bool)
        truncated = np.empty(active.size, dtype=bool)
        for j, i in enumerate(active):
            a = int(action[j]) if action.ndim == 1 else action[j]
            next_obs[j], reward[j], terminated[j], truncated[j], _ = envs[i].step(a)
        steps.append(
            {
                "slot": active,
                "obs": obs[active],
                "action": action,
                "reward": reward,
                "next_obs": next_obs,
                "terminated": terminated,
                "truncated": truncated & ~terminated,
                **extra,
            }
        )
        obs[active] = next_obs
        active = active[~(terminated | truncated)]
    columns = {k: np.concatenate([s[k] for s in steps]) for k in steps[0]}
    order = np.argsort(columns["slot"], kind="stable")
    return {k: v[order] for k, v in columns.items()}


def evaluate_policy(env_id: str, act: Act, episodes: int, seed: int) -> np.ndarray:
    """Undiscounted return of each of ``episodes`` episodes of ``act`` in the real environment.
    All episodes run in lockstep: ``act`` sees the active observations [n_active, obs_dim] once
    per time step and returns [n_active] discrete or [n_active, 1] continuous actions."""
    space = ACTION_SPACES[_checked(env_id)]

    def behave(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        action = np.asarray(act(obs))
        if space.discrete:
            return action.reshape(len(obs)).astype(np.int64), {}
        return action.reshape(len(obs), space.dim).astype(np.float32), {}

    envs = [gym.make(env_id) for _ in range(episodes)]
    seeds = np.random.SeedSequence(seed).generate_state(episodes)
    rows = _rollout(envs, seeds, behave)
    return np.bincount(rows["slot"], weights=rows["reward"], minlength=episodes)


def _random_act(env_id: str, rng: np.random.Generator) -> Act:
    """Uniform random actions."""
    if ACTION_SPACES[env_id].discrete:
        return lambda obs: rng.integers(0, ACTION_SPACES[env_id].n, len(obs))
    return lambda obs: rng.uniform(-MAX_TORQUE, MAX_TORQUE, (len(obs), 1))


def _controller_act(env_id: str, name: str) -> Act:
    """Controller ``name`` of ``env_id`` as a batch policy for :func:`evaluate_policy`."""
    controller = CONTROLLERS[_checked(env_id)][name]
    if ACTION_SPACES[env_id].discrete:
        return controller
    return lambda obs: controller(obs)[:, None]


def expert_act(env_id: str) -> Act:
    """The noise-free expert controller as a batch policy for :func:`evaluate_policy`."""
    return _controller_act(env_id, "expert")


def medium_act(env_id: str) -> Act:
    """The noise-free medium controller (what behaviour cloning of ``medium`` would recover)."""
    return _controller_act(env_id, "medium")


@cache
def reference_returns(env_id: str) -> tuple[float, float]:
    """(R_random, R_expert): mean returns of the uniform random policy and of the noise-free
    expert over 100 episodes with a fixed seed; the anchors of :func:`normalised_score`."""
    rng = np.random.default_rng(_REFERENCE_SEED)
    random = evaluate_policy(env_id, _random_act(env_id, rng), _REFERENCE_EPISODES, _REFERENCE_SEED)
    expert = evaluate_policy(env_id, expert_act(env_id), _REFERENCE_EPISODES, _REFERENCE_SEED)
    return float(random.mean()), float(expert.mean())


def normalised_score(returns: np.ndarray | float, env_id: str) -> float:
    """D4RL normalised score 100 · (R - R_random) / (R_expert - R_random) of the mean return R."""
    random, expert = reference_returns(env_id)
    return 100.0 * (float(np.mean(returns)) - random) / (expert - random)


def level_epsilon(env_id: str, level: str, progress: float) -> float:
    """Uniform-action probability of ``level`` after ``progress`` ∈ [0, 1) of the dataset: fixed
    per level, except ``mixed``, which moves linearly from random (1) to medium's, so its
    policies go from uniform to the medium behaviour."""
    if level == "mixed":
        medium = EPSILON[env_id]["medium"]
        return 1.0 - progress * (1.0 - medium)
    return EPSILON[env_id][level]


def make_control_dataset(env_id: str, level: str, n_steps: int, seed: int) -> Transitions:
    """Whole behaviour episodes of ``level`` in ``env_id`` until at least ``n_steps`` rows.

    Episodes run in lockstep waves of up to 32; for ``mixed`` each wave's epsilon follows the
    fraction of rows logged before it. Time-limit ends are truncated (not terminated) with the
    real final observation as ``next_obs``; CartPole falls are terminated. Deterministic in seed.
    """
    if level not in LEVELS:
        raise ValueError(f"level must be one of {LEVELS}, got {level!r}")
    if n_steps < 1:
        raise ValueError(f"n_steps must be at least 1, got {n_steps}")
    max_steps = gym.spec(_checked(env_id)).max_episode_steps
    rng = np.random.default_rng(seed)
    controller = behaviour_controller(env_id, level)
    envs = [gym.make(env_id) for _ in range(min(_MAX_WAVE, -(-n_steps // max_steps)))]
    parts: list[dict[str, np.ndarray]] = []
    logged = episodes = 0
    while logged < n_steps:
        epsilon = level_epsilon(env_id, level, logged / n_steps)
        wave = int(np.clip(-(-(n_steps - logged) // max_steps), 1, len(envs)))
        seeds = rng.integers(0, 2**31, wave)
        behave = partial(sample_behaviour, env_id, controller, epsilon, rng=rng)
        rows = _rollout(envs[:wave], seeds, behave)
        ends = np.cumsum(np.bincount(rows["slot"], minlength=wave))
        keep = min(int(np.searchsorted(ends, n_steps - logged)) + 1, wave)
        rows = {k: v[: ends[keep - 1]] for k, v in rows.items()}
        rows["episode"] = rows.pop("slot") + episodes
        parts.append(rows)
        logged += int(ends[keep - 1])
        episodes += keep
    columns = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return _transitions(env_id, level, columns)


def _transitions(env_id: str, level: str, columns: dict[str, np.ndarray]) -> Transitions:
    """Pack rolled-out columns as :class:`Transitions`; every row has its real next observation."""
    space = ACTION_SPACES[env_id]
    data = Transitions(
        obs=columns["obs"].astype(np.float32),
        action=columns["action"].astype(np.int64 if space.discrete else np.float32),
        reward=columns["reward"],
        next_obs=columns["next_obs"].astype(np.float32),
        terminated=columns["terminated"],
        truncated=columns["truncated"],
        has_next_obs=np.ones(len(columns["reward"]), dtype=bool),
        episode=columns["episode"].astype(np.int64),
        action_space=space,
        propensity=columns["propensity"],
        action_probs=columns.get("action_probs"),
        info={"env_id": env_id, "level": level, "gamma": GAMMA},
    )
    data.info["behaviour_mean_return"] = float(data.episode_returns().mean())
    return data

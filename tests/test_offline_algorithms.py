"""BC, CQL, IQL, TD3+BC and BCQ against known answers: the monograph's extrapolation example,
Q* of a tabular MDP by value iteration, a known behaviour policy, TD3+BC's fixed point on a
one-state bandit, and exact save/load and resume."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from evals.calibration import expected_calibration_error, mean_nll
from models.errors import DivergenceError
from models.offline.config import (
    BCConfig,
    BCQConfig,
    CQLConfig,
    IQLConfig,
    LoopConfig,
    TD3BCConfig,
)
from models.offline.data import ActionSpace, Transitions
from models.offline.policy import OfflinePolicy
from models.offline.replay import ObsNormaliser, ReplayTensors
from models.offline.train import fit, make_algorithm
from models.state import META_FILE

REPO = Path(__file__).resolve().parents[1]


def one_step_data(obs, action, reward, space) -> Transitions:
    n = len(obs)
    return Transitions(
        obs=obs.astype(np.float32),
        action=action,
        reward=reward.astype(np.float32),
        next_obs=obs.astype(np.float32),
        terminated=np.ones(n, bool),
        truncated=np.zeros(n, bool),
        has_next_obs=np.zeros(n, bool),
        episode=np.arange(n),
        action_space=space,
    )


def train(algorithm, replay: ReplayTensors, steps: int, batch: int, seed: int = 0) -> None:
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        algorithm.update(replay.sample(batch, generator))


# ---- the monograph's one-state extrapolation example (§16.2.2) -------------------------------
def extrapolation_q(alpha: float) -> np.ndarray:
    """Q(s, ·) after training from an optimistic Q(a3) = 0.9 on 100×a1 (mean 0.5), 100×a2 (0.3)."""
    rng = np.random.default_rng(0)
    action = np.repeat([0, 1], 100)
    reward = np.where(action == 0, 0.5, 0.3) + rng.normal(0, 0.05, 200)
    reward += np.where(action == 0, 0.5, 0.3) - np.array(
        [reward[action == a].mean() for a in action]
    )  # exact sample means 0.5 and 0.3
    space = ActionSpace("discrete", n=3)
    data = one_step_data(np.ones((200, 1)), action, reward, space)
    cfg = CQLConfig(alpha=alpha, hidden_sizes=[], normalise_obs=False, critic_lr=0.01)
    algorithm = make_algorithm("cql", 1, space, cfg, torch.Generator().manual_seed(0))
    with torch.no_grad():
        layer = algorithm.q.net.members[0][0]
        layer.weight.zero_()
        layer.bias.copy_(torch.tensor([0.0, 0.0, 0.9]))
        algorithm.q_target.load_state_dict(algorithm.q.state_dict())
    train(algorithm, ReplayTensors(data, ObsNormaliser.fit(data.obs, False)), 1500, 64)
    with torch.no_grad():
        return algorithm.q(torch.ones(1, 1))[0, 0].numpy()


def test_fitted_q_without_pessimism_picks_the_unseen_action():
    q = extrapolation_q(alpha=0.0)
    assert q[:2] == pytest.approx([0.5, 0.3], abs=0.02)
    assert q[2] == pytest.approx(0.9, abs=1e-6)  # no data, no gradient: the fiction survives
    assert q.argmax() == 2


def test_discrete_cql_prices_out_the_unseen_action():
    q = extrapolation_q(alpha=1.0)
    assert q[2] < q[1] < q[0]
    assert q.argmax() == 0


# ---- tabular MDP: Q* by value iteration -------------------------------------------------------
def tabular_mdp(seed: int = 0, n_states: int = 5, n_actions: int = 3, gamma: float = 0.8):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(n_states) * 0.5, size=(n_states, n_actions))
    r = rng.uniform(0.0, 0.2, size=(n_states, n_actions))
    q = np.zeros((n_states, n_actions))
    for _ in range(2000):
        q = r + gamma * p @ q.max(1)
    return p, r, q, gamma


def full_coverage_data(p, r, samples_per_pair: int, seed: int = 1) -> Transitions:
    """Every (s, a) with ``samples_per_pair`` next states drawn from P(·|s, a); one-hot obs."""
    rng = np.random.default_rng(seed)
    n_states, n_actions = r.shape
    s = np.repeat(np.arange(n_states), n_actions * samples_per_pair)
    a = np.tile(np.repeat(np.arange(n_actions), samples_per_pair), n_states)
    s_next = np.array([rng.choice(n_states, p=p[si, ai]) for si, ai in zip(s, a, strict=True)])
    eye = np.eye(n_states, dtype=np.float32)
    n = len(s)
    return Transitions(
        obs=eye[s],
        action=a,
        reward=r[s, a].astype(np.float32),
        next_obs=eye[s_next],
        terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool),
        has_next_obs=np.ones(n, bool),
        episode=np.arange(n),
        action_space=ActionSpace("discrete", n=n_actions),
    )


def empirical_q_star(data: Transitions, r, gamma) -> np.ndarray:
    """Q* of the MDP whose transition probabilities are the dataset's empirical frequencies."""
    n_states, n_actions = r.shape
    s, s2 = data.obs.argmax(1), data.next_obs.argmax(1)
    counts = np.zeros((n_states, n_actions, n_states))
    np.add.at(counts, (s, data.action, s2), 1.0)
    p_hat = counts / counts.sum(-1, keepdims=True)
    q = np.zeros_like(r)
    for _ in range(2000):
        q = r + gamma * p_hat @ q.max(1)
    return q


@pytest.fixture(scope="module")
def mdp():
    p, r, q_star, gamma = tabular_mdp()
    data = full_coverage_data(p, r, samples_per_pair=200)
    return data, r, q_star, gamma


def tabular_q(algo: str, cfg, data: Transitions, steps: int) -> np.ndarray:
    algorithm = make_algorithm(algo, data.obs_dim, data.action_space, cfg, torch.Generator())
    torch.manual_seed(0)
    train(algorithm, ReplayTensors(data, ObsNormaliser.fit(data.obs, False)), steps, 512)
    with torch.no_grad():
        return algorithm.q(torch.eye(data.obs_dim)).min(0).values.numpy()


def test_cql_without_penalty_recovers_q_star(mdp):
    data, r, q_star, gamma = mdp
    cfg = CQLConfig(
        alpha=0.0, gamma=gamma, hidden_sizes=[], normalise_obs=False, critic_lr=0.01, tau=0.05
    )
    q = tabular_q("cql", cfg, data, 3000)
    assert q == pytest.approx(empirical_q_star(data, r, gamma), abs=0.03)
    assert q == pytest.approx(q_star, abs=0.08)


def test_iql_with_expectile_near_one_recovers_q_star(mdp):
    data, r, q_star, gamma = mdp
    cfg = IQLConfig(
        expectile=0.99, gamma=gamma, hidden_sizes=[], normalise_obs=False, critic_lr=0.01, tau=0.05
    )
    q = tabular_q("iql", cfg, data, 2000)
    assert q == pytest.approx(empirical_q_star(data, r, gamma), abs=0.04)
    assert (q.argmax(1) == q_star.argmax(1)).mean() >= 0.8


# ---- BC: calibrated behaviour probabilities ---------------------------------------------------
def test_bc_recovers_a_known_softmax_behaviour():
    """Behaviour π(a|s) = softmax(W·s); BC's held-out NLL approaches the true policy's and its
    probabilities are calibrated."""
    rng = np.random.default_rng(0)
    w = np.array([[1.5, -1.0], [0.0, 1.0], [-1.5, 0.0]])
    obs = rng.normal(size=(24_000, 2))
    logits = obs @ w.T
    probs = np.exp(logits - logits.max(1, keepdims=True))
    probs /= probs.sum(1, keepdims=True)
    action = (rng.random(len(obs))[:, None] > probs.cumsum(1)).sum(1)
    space = ActionSpace("discrete", n=3)
    train_rows, test_rows = slice(0, 20_000), slice(20_000, None)
    data = one_step_data(obs[train_rows], action[train_rows], np.zeros(20_000), space)
    result = fit("bc", data, BCConfig(hidden_sizes=[64, 64]), LoopConfig(steps=2000, log_every=500))
    predicted = result.policy.action_probs(obs[test_rows])
    true_nll = mean_nll(probs[test_rows], action[test_rows])
    assert mean_nll(predicted, action[test_rows]) < true_nll + 0.02
    assert expected_calibration_error(predicted, action[test_rows]) < 0.03
    assert np.abs(predicted - probs[test_rows]).mean() < 0.03


# ---- checkpoints --------------------------------------------------------------------------------
def small_chain(kind: str, n: int = 2000, seed: int = 0) -> Transitions:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    if kind == "discrete":
        space, action = ActionSpace("discrete", n=3), rng.integers(0, 3, n)
    else:
        space = ActionSpace("continuous", dim=2, low=(-2.0, -1.0), high=(2.0, 1.0))
        action = rng.uniform(space.low, space.high, size=(n, 2)).astype(np.float32)
    episode = np.arange(n) // 10
    last = np.r_[episode[1:] != episode[:-1], True]
    return Transitions(
        obs=obs,
        action=action,
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=np.roll(obs, -1, 0),
        terminated=last & (episode % 2 == 0),
        truncated=last & (episode % 2 == 1),
        has_next_obs=~(last & (episode % 2 == 1)),
        episode=episode,
        action_space=space,
    )


CONFIGS = {
    "bc": BCConfig,
    "cql": CQLConfig,
    "iql": IQLConfig,
    "td3bc": TD3BCConfig,
    "bcq": BCQConfig,
}


@pytest.mark.parametrize(
    "algo, kind",
    [(a, k) for a in ("bc", "cql", "iql", "bcq") for k in ("discrete", "continuous")]
    + [("td3bc", "continuous")],
)
def test_save_and_load_give_identical_actions_and_probabilities(tmp_path, algo, kind):
    data = small_chain(kind)
    cfg = CONFIGS[algo](hidden_sizes=[32, 32])
    policy = fit(algo, data, cfg, LoopConfig(steps=30, log_every=10, checkpoint_every=10)).policy
    policy.save_pretrained(tmp_path / "p")
    loaded = OfflinePolicy.from_pretrained(tmp_path / "p")
    assert json.loads((tmp_path / "p" / "config.json").read_text())["algorithm"] == algo
    obs = np.random.default_rng(5).normal(size=(64, 3)).astype(np.float32)
    assert np.array_equal(policy.act(obs), loaded.act(obs))
    if kind == "discrete":
        assert np.array_equal(policy.action_probs(obs), loaded.action_probs(obs))
        assert loaded.action_probs(obs).sum(1) == pytest.approx(np.ones(64))
    elif algo != "cql" or loaded.mode == "stochastic":
        stochastic = OfflinePolicy.from_pretrained(tmp_path / "p", mode="stochastic")
        a = stochastic.sample(obs, seed=3)
        assert np.array_equal(
            a, OfflinePolicy.from_pretrained(tmp_path / "p", "stochastic").sample(obs, seed=3)
        )
        assert (a >= np.array(data.action_space.low)).all()
        assert (a <= np.array(data.action_space.high)).all()
        assert np.isfinite(stochastic.log_prob(obs, a)).all()


RESUME_SCRIPT = """
import sys, numpy as np, torch
sys.path.insert(0, {repo!r}); sys.path.insert(0, {tests!r})
torch.set_num_threads(1)
from pathlib import Path
from safetensors.torch import save_file
from models.offline.config import IQLConfig, LoopConfig
from models.offline.train import fit
from test_offline_algorithms import small_chain
out = Path(sys.argv[1])
loop = LoopConfig(steps=int(sys.argv[2]), log_every=20, checkpoint_every=40, seed=7)
result = fit("iql", small_chain("continuous"), IQLConfig(hidden_sizes=[32, 32]), loop,
             metrics_path=out / "metrics.jsonl", resume_dir=out / "resume")
state = {{f"{{m}}/{{k}}": v.contiguous() for m, mod in result.algorithm.modules.items()
         for k, v in mod.state_dict().items()}}
save_file(state, str(out / "final.safetensors"))
print("resumed_from", result.resumed_from)
"""


def run_training(out: Path, steps: int) -> subprocess.Popen:
    script = RESUME_SCRIPT.format(repo=str(REPO), tests=str(REPO / "tests"))
    return subprocess.Popen(
        [sys.executable, "-c", script, str(out), str(steps)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_resume_after_kill_reproduces_the_uninterrupted_weights(tmp_path):
    from safetensors.torch import load_file

    steps = 1200
    clean = run_training(tmp_path / "clean", steps)
    killed = run_training(tmp_path / "killed", steps)
    marker = tmp_path / "killed" / "resume" / META_FILE
    deadline = time.monotonic() + 120
    while not marker.exists() and killed.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert killed.poll() is None, "training finished before it could be killed"
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    resumed = run_training(tmp_path / "killed", steps)
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    resumed_from = int(out.split()[-1])
    assert 0 < resumed_from < steps
    assert clean.wait(timeout=300) == 0, clean.stderr.read()
    a = load_file(str(tmp_path / "clean" / "final.safetensors"))
    b = load_file(str(tmp_path / "killed" / "final.safetensors"))
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    log_a = (tmp_path / "clean" / "metrics.jsonl").read_text()
    assert log_a == (tmp_path / "killed" / "metrics.jsonl").read_text()
    assert len(log_a.splitlines()) == steps // 20


def test_divergence_stops_with_a_clear_message_and_keeps_the_last_good_checkpoint(tmp_path):
    """γ = 1 with reward 1 forever and no episode end: Q has no fixed point and grows until it
    crosses the limit; training stops there and the checkpoint before the crossing is kept."""
    n = 512
    data = Transitions(
        obs=np.ones((n, 1), np.float32),
        action=np.zeros(n, np.int64),
        reward=np.ones(n, np.float32),
        next_obs=np.ones((n, 1), np.float32),
        terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool),
        has_next_obs=np.ones(n, bool),
        episode=np.zeros(n, np.int64),
        action_space=ActionSpace("discrete", n=2),
    )
    cfg = CQLConfig(hidden_sizes=[], normalise_obs=False, gamma=1.0, critic_lr=0.5, tau=1.0)
    loop = LoopConfig(steps=5000, log_every=10, checkpoint_every=10, q_limit=20.0)
    with pytest.raises(DivergenceError, match=r"cql diverged at step (\d+): q/mean=") as err:
        fit("cql", data, cfg, loop, resume_dir=tmp_path / "resume")
    diverged_at = int(err.value.args[0].split("step ")[1].split(":")[0])
    kept = json.loads((tmp_path / "resume" / META_FILE).read_text())["step"]
    assert 10 <= kept < diverged_at


def test_discrete_cql_exports_its_own_polyak_average_of_the_q_network():
    """``export_tau``: after each step θ_e ← (1 − τ_e)·θ_e + τ_e·θ. Replaying the online
    network's iterates by hand gives the exported weights; τ_e = 1 exports the online network
    itself, and without ``export_tau`` the policy is the target network's."""
    data = small_chain("discrete", n=400)
    loop = LoopConfig(steps=30, log_every=10, checkpoint_every=10, eval_every=10)
    cfg = CQLConfig(hidden_sizes=[8], batch_size=32, alpha=0.5, export_tau=0.2)

    normaliser = ObsNormaliser.fit(data.obs, cfg.normalise_obs)
    replay = ReplayTensors(data, normaliser, cfg.reward_scale)
    torch.manual_seed(loop.seed)
    generator = torch.Generator().manual_seed(loop.seed)
    algorithm = make_algorithm("cql", data.obs_dim, data.action_space, cfg, generator)
    average = {k: v.clone() for k, v in algorithm.q.state_dict().items()}
    for _ in range(loop.steps):
        algorithm.update(replay.sample(cfg.batch_size, generator))
        for k, v in algorithm.q.state_dict().items():
            average[k] = 0.8 * average[k] + 0.2 * v
    exported = fit("cql", data, cfg, loop).policy.network.state_dict()
    for k, v in exported.items():
        assert torch.allclose(v, average[k], atol=1e-6), k
    online = algorithm.q.state_dict()
    assert any(not torch.allclose(exported[k], online[k], atol=1e-4) for k in online)

    copy_of_online = fit("cql", data, cfg.model_copy(update={"export_tau": 1.0}), loop)
    for k, v in copy_of_online.policy.network.state_dict().items():
        assert torch.allclose(v, online[k], atol=1e-6), k
    target = fit("cql", data, cfg.model_copy(update={"export_tau": None}), loop)
    for k, v in target.policy.network.state_dict().items():
        assert torch.allclose(v, algorithm.q_target.state_dict()[k], atol=1e-6), k


# ---- TD3+BC and BCQ ---------------------------------------------------------------------------
def one_state_bandit(n: int = 2000, seed: int = 0) -> Transitions:
    """One state, actions uniform on [−1, 1], reward 1 − (a − 0.5)²."""
    rng = np.random.default_rng(seed)
    action = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    space = ActionSpace("continuous", dim=1, low=(-1.0,), high=(1.0,))
    return one_step_data(np.ones((n, 1)), action, 1 - (action[:, 0] - 0.5) ** 2, space)


def td3bc_fixed_point(alpha: float, data_mean: float) -> float:
    """argmin_π −λ·Q(π) + E(π − a)² with Q(π) = 1 − (π − 0.5)² and λ = α/|Q(π)|: setting the
    derivative to zero, π = (λ/2 + ā)/(λ + 1), solved by iteration."""
    pi = data_mean
    for _ in range(200):
        lam = alpha / (1 - (pi - 0.5) ** 2)
        pi = (0.5 * lam + data_mean) / (lam + 1)
    return pi


def test_td3bc_settles_where_its_loss_balances_q_against_the_data():
    """α = 1 on the one-state bandit: π = 0.257 by hand (the optimum is 0.5, the data's mean
    0); α → 0 is behaviour cloning, the data's mean."""
    data = one_state_bandit()
    loop = LoopConfig(steps=1500, log_every=500, checkpoint_every=500)
    mean = float(data.action.mean())
    obs = np.ones((1, 1), np.float32)
    for alpha, expected, tol in ((1.0, td3bc_fixed_point(1.0, mean), 0.03), (1e-3, mean, 0.03)):
        cfg = TD3BCConfig(alpha=alpha, hidden_sizes=[32, 32], normalise_obs=False)
        action = fit("td3bc", data, cfg, loop).policy.act(obs)[0, 0]
        assert action == pytest.approx(expected, abs=tol), alpha
    assert td3bc_fixed_point(1.0, 0.0) == pytest.approx(0.2566, abs=1e-3)


def test_td3bc_refuses_discrete_actions():
    with pytest.raises(ValueError, match="td3bc is for continuous actions"):
        fit("td3bc", small_chain("discrete", n=100), TD3BCConfig(), LoopConfig(steps=1))


def test_discrete_bcq_never_takes_the_action_the_data_never_shows():
    """The monograph's extrapolation example: Q(a3) starts optimistic (0.9) and a3 is never
    logged. BCQ's filter removes it (its score is −inf), so the policy takes a1, whose Q
    approaches its mean reward 0.5 — where Q-learning without pessimism would take a3."""
    action = np.repeat([0, 1], 100)
    data = one_step_data(
        np.ones((200, 1)), action, np.where(action == 0, 0.5, 0.3), ActionSpace("discrete", n=3)
    )
    cfg = BCQConfig(hidden_sizes=[], normalise_obs=False, critic_lr=0.01, generator_lr=0.01)
    algorithm = make_algorithm("bcq", 1, data.action_space, cfg, torch.Generator().manual_seed(0))
    with torch.no_grad():
        layer = algorithm.net.q.net.members[0][0]
        layer.weight.zero_()
        layer.bias.copy_(torch.tensor([0.0, 0.0, 0.9]))
        algorithm.net_target.load_state_dict(algorithm.net.state_dict())
    train(algorithm, ReplayTensors(data, ObsNormaliser.fit(data.obs, False)), 1500, 64)
    with torch.no_grad():
        scores = algorithm.net(torch.ones(1, 1))[0, 0]
    assert torch.isinf(scores[2]) and scores[2] < 0
    assert scores[:2].tolist() == pytest.approx([0.5, 0.3], abs=0.02)
    assert algorithm.net.q(torch.ones(1, 1))[0, 0, 2].item() == pytest.approx(0.9)  # never chosen


def test_continuous_bcq_stays_on_the_better_logged_action():
    """Logged actions cluster at −0.6 (reward 1) and +0.6 (reward 0), nothing between: the
    policy picks a proposal near −0.6 (within Φ = 0.05 and the VAE's spread)."""
    rng = np.random.default_rng(0)
    action = (np.where(rng.random(2000) < 0.5, -0.6, 0.6) + rng.normal(0, 0.02, 2000))[:, None]
    space = ActionSpace("continuous", dim=1, low=(-1.0,), high=(1.0,))
    data = one_step_data(np.ones((2000, 1)), action.astype(np.float32), action[:, 0] < 0, space)
    cfg = BCQConfig(hidden_sizes=[32, 32], normalise_obs=False)
    policy = fit(
        "bcq", data, cfg, LoopConfig(steps=800, log_every=400, checkpoint_every=400)
    ).policy
    assert policy.act(np.ones((1, 1), np.float32))[0, 0] == pytest.approx(-0.6, abs=0.1)


def test_td3bc_resumes_mid_actor_phase_to_the_uninterrupted_weights(tmp_path):
    """An actor update every 3rd step and a checkpoint at step 20 (not a multiple of 3): a run
    that crashes at step 30 and resumes from 20 ends with the unbroken run's weights."""
    data = small_chain("continuous", n=400)
    cfg = TD3BCConfig(hidden_sizes=[16], batch_size=32, policy_freq=3)
    loop = LoopConfig(steps=40, log_every=10, checkpoint_every=20, eval_every=10)
    clean = fit("td3bc", data, cfg, loop)

    def crash(step, _metrics):
        if step == 30:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        fit("td3bc", data, cfg, loop, resume_dir=tmp_path / "r", on_log=crash)
    resumed = fit("td3bc", data, cfg, loop, resume_dir=tmp_path / "r")
    assert resumed.resumed_from == 20
    for name, module in clean.algorithm.modules.items():
        other = resumed.algorithm.modules[name].state_dict()
        assert all(torch.equal(v, other[k]) for k, v in module.state_dict().items()), name
    assert resumed.last_metrics == clean.last_metrics


# ---- constrained CQL ----------------------------------------------------------------------------
def two_state_cmdp(seed: int = 0, n: int = 4000) -> Transitions:
    """Two states (one-hot), two actions logged uniformly. a0 earns 1 and costs 1 in both
    states; a1 is free and earns 0.9 in state A, −0.5 in state B. With expected cost ≤ 0.5 per
    session (half the sessions start in each state) the best deterministic policy takes a1 in
    A and a0 in B (value 0.95): the Lagrangian picks it for raw prices μ in (0.1, 1.5)."""
    rng = np.random.default_rng(seed)
    state, action = rng.integers(0, 2, n), rng.integers(0, 2, n)
    reward = np.where(action == 0, 1.0, np.where(state == 0, 0.9, -0.5)).astype(np.float32)
    obs = np.eye(2, dtype=np.float32)[state]
    return Transitions(
        obs=obs,
        action=action,
        reward=reward,
        next_obs=obs,
        terminated=np.ones(n, bool),
        truncated=np.zeros(n, bool),
        has_next_obs=np.zeros(n, bool),
        episode=np.arange(n),
        action_space=ActionSpace("discrete", n=2),
        info={"component.cost": (action == 0).astype(np.float64)},
    )


def test_constrained_cql_converges_to_the_known_constrained_optimum(tmp_path):
    data = two_state_cmdp()
    loop = LoopConfig(steps=1500, log_every=500, checkpoint_every=500)
    states = np.eye(2, dtype=np.float32)

    def trained(constraints):
        cfg = CQLConfig(
            hidden_sizes=[], normalise_obs=False, critic_lr=0.01, constraints=constraints
        )
        return fit("cql", data, cfg, loop, metrics_path=tmp_path / f"{len(constraints)}.jsonl")

    assert trained({}).policy.act(states).tolist() == [0, 0]  # unconstrained: a0 everywhere
    result = trained({"cost": 0.5})
    assert result.policy.act(states).tolist() == [1, 0]
    price = result.last_metrics["constraint/cost/multiplier"] / 0.5  # per raw unit of cost
    assert 0.1 < price < 1.5
    assert result.last_metrics["constraint/cost/estimate"] == pytest.approx(0.5, abs=0.05)
    assert result.last_metrics["constraint/cost/limit"] == pytest.approx(0.5)
    log = [json.loads(line) for line in (tmp_path / "1.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [500, 1000, 1500]
    assert all("constraint/cost/multiplier" in r for r in log)
    result.policy.save_pretrained(tmp_path / "p")
    loaded = OfflinePolicy.from_pretrained(tmp_path / "p")
    assert loaded.network_kind == "lagrangian_q"
    assert loaded.act(states).tolist() == [1, 0]
    assert torch.equal(loaded.network.multipliers, result.policy.network.multipliers)


def test_a_limit_of_logged_is_the_logs_own_mean_and_an_unknown_component_is_named():
    from models.offline.train import constraint_inputs

    data = two_state_cmdp(n=1000)
    inputs = constraint_inputs(data, CQLConfig(gamma=0.9, constraints={"cost": "logged"}))
    mean = float(data.info["component.cost"].mean())
    assert inputs.scale.tolist() == pytest.approx([mean])
    assert inputs.limits.tolist() == pytest.approx([1.0])  # = the logged mean, in its units
    assert inputs.costs[:, 0] == pytest.approx(data.info["component.cost"] / mean)
    with pytest.raises(KeyError, match=r"no reward component 'errors'.*\['cost'\]"):
        constraint_inputs(data, CQLConfig(constraints={"errors": 0.1}))

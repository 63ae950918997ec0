"""One typed config per offline algorithm (d3rlpy-style), recorded with every checkpoint.

Defaults are the published ones: IQL expectile 0.7, β 3.0, weight cap 100 (Kostrikov et al.
2022); CQL α 1.0 for discrete actions (Kumar et al. 2020, Atari) and 5.0 for continuous ones
(their MuJoCo runs), 10 sampled actions, critic lr 3e-4 and actor lr 1e-4; Polyak τ 0.005;
TD3+BC α 2.5, policy noise 0.2 clipped at 0.5, actor every 2nd step (Fujimoto & Gu 2021);
discrete BCQ threshold 0.3 (Fujimoto et al. 2019, "Benchmarking batch deep RL"); continuous BCQ
Φ 0.05, λ 0.75, 10 sampled actions, latent 2·action dim (Fujimoto, Meger & Precup 2019).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from models.strict import StrictConfig

Algorithm = Literal["bc", "cql", "iql", "td3bc", "bcq"]
PolicyMode = Literal["greedy", "stochastic"]
Selection = Literal["ope", "last"]

# Upper bounds of sizes and counts, shared with the OPE configs: far above any run this
# package is meant for, low enough that a typo fails validation instead of hanging a stage.
MAX_STEPS = 100_000_000
MAX_WIDTH = 65_536
MAX_LAYERS = 64
MAX_BATCH = 1 << 20
MAX_PATIENCE = 10_000
Width = Annotated[int, Field(ge=1, le=MAX_WIDTH)]
HiddenSizes = Annotated[list[Width], Field(max_length=MAX_LAYERS)]


class CommonConfig(StrictConfig):
    """Fields every algorithm has."""

    gamma: float = Field(0.99, gt=0.0, le=1.0, description="Discount factor.")
    batch_size: int = Field(256, ge=1, le=1 << 16, description="Transitions per gradient step.")
    hidden_sizes: HiddenSizes = Field(
        [256, 256], description="Hidden layer widths of every MLP (empty: linear/tabular)."
    )
    normalise_obs: bool = Field(
        True, description="Standardise observations with train-split mean/std (stored)."
    )
    reward_scale: float = Field(1.0, gt=0.0, description="Rewards are multiplied by this.")
    policy_mode: PolicyMode | None = Field(
        None,
        description="How the exported policy acts: greedy/mean or stochastic "
        "(default: stochastic for bc, greedy for the others). A TD3+BC policy acts "
        "stochastically with Gaussian noise of exploration_std before the tanh.",
    )


class BCConfig(CommonConfig):
    """Behaviour cloning: maximum likelihood of the logged actions."""

    learning_rate: float = Field(1e-3, gt=0.0, description="Adam learning rate.")
    weight_decay: float = Field(1e-4, ge=0.0, description="AdamW weight decay.")


class CQLConfig(CommonConfig):
    """Conservative Q-learning: discrete (Double DQN + CQL(H)) or continuous (SAC + CQL(H))."""

    alpha: float | None = Field(
        None,
        ge=0.0,
        description="Weight of the CQL penalty (default 1.0 discrete, 5.0 continuous).",
    )
    critic_lr: float = Field(3e-4, gt=0.0, description="Critic Adam learning rate.")
    actor_lr: float = Field(1e-4, gt=0.0, description="Actor Adam learning rate (continuous).")
    temperature_lr: float = Field(1e-4, gt=0.0, description="SAC temperature learning rate.")
    initial_temperature: float = Field(1.0, gt=0.0, description="Initial SAC temperature.")
    target_entropy: float | None = Field(
        None, description="SAC target entropy (default −action dim)."
    )
    n_action_samples: int = Field(
        10, ge=1, le=256, description="Actions sampled per source for the continuous logsumexp."
    )
    lagrangian: bool = Field(
        False, description="Tune α so the CQL gap approaches target_gap (continuous)."
    )
    target_gap: float = Field(10.0, description="CQL-Lagrange target gap τ.")
    alpha_lr: float = Field(1e-4, gt=0.0, description="Learning rate of log α (Lagrangian).")
    tau: float = Field(0.005, gt=0.0, le=1.0, description="Polyak rate of the target network.")
    export_tau: float | None = Field(
        None,
        gt=0.0,
        le=1.0,
        description="Discrete CQL: Polyak rate of a separate average of the Q network that the "
        "policy and its snapshots are exported from, slower than the target network's (unset: "
        "export the target network). It starts at the initial weights, so it needs runs of "
        "several 1/export_tau steps.",
    )

    constraints: dict[Annotated[str, Field(min_length=1)], float | Literal["logged"]] = Field(
        {},
        description="Discrete CQL as a constrained MDP: reward components (as logged, e.g. "
        "tool_errors) whose expected discounted sum per session the policy must keep at or "
        "below a limit — a number, or 'logged' for the logs' own mean. Each gets a cost Q "
        "network and a Lagrange multiplier updated by dual ascent on its estimate at the "
        "sessions' first states. The published policy is the last step's (snapshot selection "
        "values the reward only).",
    )
    multiplier_lr: float = Field(
        0.01,
        gt=0.0,
        description="Dual ascent rate of the multipliers, per step, on each constraint's "
        "violation measured in units of the logs' mean (costs are divided by it).",
    )

    def resolved_alpha(self, discrete: bool) -> float:
        return self.alpha if self.alpha is not None else (1.0 if discrete else 5.0)


class IQLConfig(CommonConfig):
    """Implicit Q-learning: expectile V, twin Q on r + γV(s′), advantage-weighted extraction."""

    expectile: float = Field(0.7, gt=0.0, lt=1.0, description="Expectile τ of the V fit.")
    beta: float = Field(3.0, ge=0.0, description="Inverse temperature β of exp(β·A).")
    weight_cap: float = Field(100.0, gt=0.0, description="Clip of the advantage weights.")
    critic_lr: float = Field(3e-4, gt=0.0, description="Q and V Adam learning rate.")
    actor_lr: float = Field(3e-4, gt=0.0, description="Policy Adam learning rate.")
    tau: float = Field(0.005, gt=0.0, le=1.0, description="Polyak rate of the target network.")


class TD3BCConfig(CommonConfig):
    """TD3+BC (continuous actions): TD3 with the actor loss −λ·Q(s, π(s)) + (π(s) − a)²,
    λ = α / mean|Q(s, π(s))|."""

    alpha: float = Field(2.5, gt=0.0, description="α of λ = α / mean|Q|: weight of the Q term.")
    critic_lr: float = Field(3e-4, gt=0.0, description="Twin critics' Adam learning rate.")
    actor_lr: float = Field(3e-4, gt=0.0, description="Actor Adam learning rate.")
    policy_noise: float = Field(
        0.2, ge=0.0, description="Std of the target policy smoothing noise (in the [-1, 1] box)."
    )
    noise_clip: float = Field(0.5, ge=0.0, description="Clip of the target smoothing noise.")
    policy_freq: int = Field(
        2, ge=1, le=1000, description="Critic steps per actor and target update."
    )
    tau: float = Field(0.005, gt=0.0, le=1.0, description="Polyak rate of the target networks.")
    exploration_std: float = Field(
        0.1,
        gt=0.0,
        le=10.0,
        description="Std of the Gaussian (before the tanh) the exported policy samples with in "
        "stochastic mode, the density OPE's importance weights use.",
    )


class BCQConfig(CommonConfig):
    """Batch-constrained Q-learning: Q-learning restricted to actions the behaviour model finds
    likely. Discrete: a generative classifier G(a|s) and the filter G(a|s)/max G ≥ threshold.
    Continuous: a conditional VAE of the logged actions, a perturbation model within ±Φ, twin
    critics with the soft clipped double-Q target."""

    threshold: float = Field(
        0.3,
        ge=0.0,
        le=1.0,
        description="Discrete: an action is allowed where G(a|s)/max_a' G(a'|s) ≥ threshold "
        "(0: Q-learning over every action; 1: only the most likely action).",
    )
    critic_lr: float = Field(1e-3, gt=0.0, description="Q network Adam learning rate.")
    generator_lr: float = Field(1e-3, gt=0.0, description="Behaviour model's Adam learning rate.")
    actor_lr: float = Field(
        1e-3, gt=0.0, description="Perturbation model's Adam learning rate (continuous)."
    )
    perturbation: float = Field(
        0.05, ge=0.0, le=2.0, description="Continuous: Φ, the largest perturbation per dimension."
    )
    clipped_double_q: float = Field(
        0.75,
        ge=0.0,
        le=1.0,
        description="Continuous: λ of the target λ·min(Q1, Q2) + (1 − λ)·max(Q1, Q2).",
    )
    n_action_samples: int = Field(
        10, ge=1, le=256, description="Continuous: VAE actions scored per state."
    )
    latent_dim: int | None = Field(
        None, ge=1, le=MAX_WIDTH, description="Continuous VAE latent size (default 2·action dim)."
    )
    tau: float = Field(0.005, gt=0.0, le=1.0, description="Polyak rate of the target networks.")


class LoopConfig(StrictConfig):
    """The training loop around any algorithm."""

    steps: int = Field(20_000, ge=1, le=MAX_STEPS, description="Gradient steps.")
    log_every: int = Field(250, ge=1, le=MAX_STEPS, description="Steps between metric records.")
    checkpoint_every: int = Field(
        2_000, ge=1, le=MAX_STEPS, description="Steps between resumable checkpoints (kill-safe)."
    )
    eval_every: int = Field(
        500,
        ge=1,
        le=MAX_STEPS,
        description="Steps between candidate snapshots of the policy network (the last step is "
        "always one); selection chooses among them.",
    )
    selection: Selection = Field(
        "ope",
        description="Which snapshot the cql, iql, td3bc and bcq stages publish: 'ope' (the "
        "highest cheap FQE estimate of the value on the validation split) or 'last' (the final "
        "step). BC, the behaviour estimate, always publishes its last step.",
    )
    selection_fqe_steps: int = Field(
        3000,
        ge=1,
        le=MAX_STEPS,
        description="Gradient steps of each snapshot's FQE fit (selection = 'ope'). Too few "
        "under-propagate values and favour early snapshots: on the simulator (4 seeds, 10 "
        "snapshots of a 5,000-step CQL run, each valued exactly) 1,000 steps chose snapshots "
        "89.4% of the way from the behaviour to the optimum, 3,000 steps 89.9%, against 90.3% "
        "for the best snapshot of each seed (500 steps: rank correlation 0.83 with the exact "
        "values).",
    )
    selection_fqe_hidden_sizes: HiddenSizes = Field(
        [64, 64], description="Hidden widths of the selection FQE's Q network."
    )
    q_limit: float = Field(
        1e6, gt=0.0, description="Stop as diverged when |Q| or a loss exceeds this (or is NaN)."
    )
    seed: int = Field(0, ge=0, description="Seed of initialisation and batch sampling.")
    workers: int = Field(
        1,
        ge=1,
        le=1024,
        description="Data-parallel training processes, on Ray Train (torch DDP over gloo; needs "
        "[run].engine = 'ray'). Each computes the loss on batch_size / workers rows of every "
        "global batch and the gradients are averaged, so training follows the one-process run "
        "to float rounding.",
    )
    threads: int = Field(
        1,
        ge=1,
        le=256,
        description="torch intra-op threads; small MLPs train fastest on one, and a busy "
        "machine makes more threads much slower.",
    )

    @model_validator(mode="after")
    def _checkpoints_on_log_steps(self) -> LoopConfig:
        if self.checkpoint_every % self.log_every:
            raise ValueError(
                f"checkpoint_every ({self.checkpoint_every}) must be a multiple of log_every "
                f"({self.log_every}), so a resumed run logs exactly what an unbroken one does"
            )
        return self


ALGORITHM_CONFIGS: dict[str, type[CommonConfig]] = {
    "bc": BCConfig,
    "cql": CQLConfig,
    "iql": IQLConfig,
    "td3bc": TD3BCConfig,
    "bcq": BCQConfig,
}


def default_policy_mode(algo: str, config: CommonConfig) -> PolicyMode:
    if config.policy_mode is not None:
        return config.policy_mode
    return "stochastic" if algo == "bc" else "greedy"

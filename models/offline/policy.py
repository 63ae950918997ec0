"""A trained offline-RL policy as OPE and deployment see it, saved as safetensors + config.json.

``OfflinePolicy`` wraps the one module a policy needs (the Q network of discrete CQL, the actor
otherwise) with the observation normaliser and the action space recorded at training time, and
answers in the environment's units:

- ``action_probs(obs) -> [N, A]`` (discrete), ``log_prob(obs, action) -> [N]`` (log probability,
  or log density in the action box's units), ``sample(obs, seed)``, ``act(obs)`` (greedy/mean).

A greedy policy is deterministic: its ``action_probs`` are one-hot and its ``log_prob`` is 0 on
its action and −inf elsewhere (continuous greedy policies have no density; ``log_prob`` raises).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from models.offline.config import ALGORITHM_CONFIGS, CommonConfig, PolicyMode
from models.offline.data import ActionSpace
from models.offline.networks import (
    BatchConstrainedActor,
    BatchConstrainedQ,
    CategoricalPolicy,
    DeterministicPolicy,
    DiscreteQ,
    LagrangianQ,
    SquashedGaussianPolicy,
)
from models.offline.replay import ObsNormaliser, from_unit_box, log_unit_box_jacobian, to_unit_box

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
FORMAT = "rlpipe-offline-policy/1"


# networks that score actions and act greedily on the scores
Q_KINDS = frozenset({"q", "bcq", "lagrangian_q"})


def policy_network(kind: str, obs_dim: int, space: ActionSpace, config: CommonConfig):
    """The exported module: 'q' (discrete Q, greedy), 'bcq' (discrete BCQ's constrained Q,
    greedy), 'lagrangian_q' (constrained CQL's reward and cost critics with their multipliers,
    greedy), 'bcq_actor' (continuous BCQ's proposals, perturbation and critic), 'deterministic'
    (TD3+BC's actor) or 'actor' (categorical or tanh-Gaussian), shaped by the algorithm's
    ``config``. Their fixed settings (BCQ's threshold and latents, the exploration noise) are
    buffers, loaded with the weights."""
    hidden = tuple(config.hidden_sizes)
    if kind == "q":
        return DiscreteQ(obs_dim, space.n, hidden)
    if kind == "bcq":
        return BatchConstrainedQ(obs_dim, space.n, hidden)
    if kind == "lagrangian_q":
        return LagrangianQ(obs_dim, space.n, hidden, len(config.constraints))
    if kind == "bcq_actor":
        latent = config.latent_dim if config.latent_dim is not None else 2 * space.dim
        return BatchConstrainedActor(obs_dim, space.dim, hidden, latent, config.n_action_samples)
    if kind == "deterministic":
        return DeterministicPolicy(obs_dim, space.dim, hidden)
    if space.discrete:
        return CategoricalPolicy(obs_dim, space.n, hidden)
    return SquashedGaussianPolicy(obs_dim, space.dim, hidden)


class OfflinePolicy:
    def __init__(
        self,
        network: nn.Module,
        network_kind: str,
        space: ActionSpace,
        normaliser: ObsNormaliser,
        mode: PolicyMode,
        config: dict[str, Any],
        temperature: float = 1.0,
    ) -> None:
        if network_kind in Q_KINDS and mode != "greedy":
            raise ValueError("a Q-network policy (discrete CQL, BCQ) can only act greedily")
        self.network = network.eval()
        self.network_kind = network_kind
        self.action_space = space
        self.normaliser = normaliser
        self.mode = mode
        self.config = config
        self.temperature = temperature  # softmax(logits / T): calibration of a stochastic policy

    def with_mode(self, mode: PolicyMode) -> OfflinePolicy:
        """The same network acting greedily or stochastically."""
        return OfflinePolicy(
            self.network,
            self.network_kind,
            self.action_space,
            self.normaliser,
            mode,
            self.config,
            self.temperature,
        )

    # ---- persistence -----------------------------------------------------------------------
    def save_pretrained(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = {k: v.contiguous() for k, v in self.network.state_dict().items()}
        save_file(state, str(path / WEIGHTS_NAME), metadata={"format": FORMAT})
        config = {
            **self.config,
            "format": FORMAT,
            "network": self.network_kind,
            "policy_mode": self.mode,
            "temperature": self.temperature,
            "action_space": self.action_space.to_dict(),
            "obs_dim": int(self.normaliser.mean.size),
            "obs_normaliser": {
                "mean": self.normaliser.mean.tolist(),
                "std": self.normaliser.std.tolist(),
            },
        }
        (path / CONFIG_NAME).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")

    @classmethod
    def from_pretrained(cls, path: str | Path, mode: PolicyMode | None = None) -> OfflinePolicy:
        """Load a policy directory; ``mode`` overrides how it acts (greedy or stochastic)."""
        path = Path(path)
        config_file = path / CONFIG_NAME
        if not config_file.is_file():
            raise FileNotFoundError(f"{path}: no {CONFIG_NAME}; not an offline-RL policy directory")
        config = json.loads(config_file.read_text())
        if config.get("format") != FORMAT:
            raise ValueError(f"{config_file}: format {config.get('format')!r}, expected {FORMAT}")
        space = ActionSpace.from_dict(config["action_space"])
        algo_config = ALGORITHM_CONFIGS[config["algorithm"]].model_validate(
            config["hyperparameters"]
        )
        network = policy_network(config["network"], config["obs_dim"], space, algo_config)
        network.load_state_dict(load_file(str(path / WEIGHTS_NAME)))
        norm = config["obs_normaliser"]
        normaliser = ObsNormaliser(
            np.asarray(norm["mean"], np.float32), np.asarray(norm["std"], np.float32)
        )
        keep = {
            k: v for k, v in config.items() if k in ("algorithm", "hyperparameters", "training")
        }
        return cls(
            network, config["network"], space, normaliser, mode or config["policy_mode"], keep
        )

    # ---- acting ----------------------------------------------------------------------------
    def _obs(self, obs: np.ndarray) -> torch.Tensor:
        obs = np.asarray(obs, np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.normaliser.mean.size:
            raise ValueError(f"obs must be [N, {self.normaliser.mean.size}], got {obs.shape}")
        return torch.from_numpy(self.normaliser(obs))

    @torch.no_grad()
    def logits(self, obs: np.ndarray) -> torch.Tensor:
        """Action scores [N, A] before temperature: Q values (discrete CQL, BCQ: −inf on the
        actions it excludes) or policy logits."""
        x = self._obs(obs)
        return self.network(x)[0] if self.network_kind in Q_KINDS else self.network(x)

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        """π(·|s) [N, A] for a discrete policy (one-hot when greedy)."""
        if not self.action_space.discrete:
            raise TypeError("action_probs is defined for discrete actions; use log_prob")
        scores = self.logits(obs)
        if self.mode == "greedy":
            return np.eye(self.action_space.n)[scores.argmax(-1).numpy()]
        return torch.softmax(scores.double() / self.temperature, -1).numpy()

    def log_prob(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """log π(a|s) [N] in the environment's action units."""
        space = self.action_space
        if space.discrete:
            probs = self.action_probs(obs)
            with np.errstate(divide="ignore"):
                return np.log(probs[np.arange(len(probs)), np.asarray(action, np.int64)])
        if self.mode == "greedy":
            raise ValueError(
                "a greedy continuous policy has no density; load with mode='stochastic'"
            )
        unit = torch.from_numpy(to_unit_box(np.asarray(action, np.float32), space))
        with torch.no_grad():
            logp = self.network.log_prob(self._obs(obs), unit).double().numpy()
        return logp + log_unit_box_jacobian(space)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The greedy (discrete) or mean (continuous) action [N] / [N, A]."""
        if self.action_space.discrete:
            return self.logits(obs).argmax(-1).numpy()
        with torch.no_grad():
            return from_unit_box(self.network.mode(self._obs(obs)).numpy(), self.action_space)

    def sample(self, obs: np.ndarray, seed: int | None = None) -> np.ndarray:
        """An action drawn from π(·|s) (the greedy action for a greedy policy)."""
        if self.mode == "greedy":
            return self.act(obs)
        generator = torch.Generator().manual_seed(0 if seed is None else seed)
        if self.action_space.discrete:
            probs = torch.from_numpy(self.action_probs(obs))
            return torch.multinomial(probs, 1, generator=generator).squeeze(-1).numpy()
        with torch.no_grad():
            unit, _ = self.network.rsample(self._obs(obs), generator)
        return from_unit_box(unit.numpy(), self.action_space)


def constant_policy(action: int, space: ActionSpace, normaliser: ObsNormaliser) -> OfflinePolicy:
    """The deterministic policy that takes discrete ``action`` in every state: a negative
    control for the gate (its value is what the logs say that action earns everywhere).
    ``normaliser`` is the data's, so the value models OPE fits for it see the features as
    they see a trained policy's."""
    if not space.discrete:
        raise ValueError("a constant policy needs a discrete action space")
    if not 0 <= action < space.n:
        raise ValueError(f"action {action} is not one of the {space.n} actions")
    network = CategoricalPolicy(int(normaliser.mean.size), space.n, ())
    with torch.no_grad():
        network.net[-1].weight.zero_()
        network.net[-1].bias.copy_(torch.nn.functional.one_hot(torch.tensor(action), space.n))
    return OfflinePolicy(network, "actor", space, normaliser, "greedy", {"constant_action": action})

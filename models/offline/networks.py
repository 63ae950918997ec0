"""Networks for offline RL: MLP ensembles (twin critics), value heads and
policies for discrete (categorical) and continuous (tanh-squashed Gaussian, deterministic)
actions, and BCQ's batch-constrained Q network.

Continuous actions are handled in the normalised box [-1, 1]^A; the policy wrapper in
``models.offline.policy`` maps them to the environment's bounds.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from models.offline.losses import bcq_allowed, lagrangian_scores

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
ATANH_EPS = 1e-6


class EnsembleMLP(nn.Module):
    """E independent MLPs on the same input: [B, i] → [E, B, o] (twin critics when E = 2).

    Separate ``nn.Linear`` stacks rather than one batched matmul: on CPU, at the batch sizes
    CQL's sampled actions produce (B·K rows), per-member GEMMs are as fast or faster.
    """

    def __init__(self, members: int, in_features: int, hidden: tuple[int, ...], out: int) -> None:
        super().__init__()
        self.members = nn.ModuleList(mlp(in_features, hidden, out) for _ in range(members))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([member(x) for member in self.members])


def mlp(in_features: int, hidden: tuple[int, ...], out: int) -> nn.Sequential:
    """Plain MLP with ReLU hidden layers."""
    sizes = (in_features, *hidden)
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(sizes[-1], out))
    return nn.Sequential(*layers)


class DiscreteQ(nn.Module):
    """Q(s, ·) for every action: obs [B, D] → [E, B, A]."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...], members: int = 1):
        super().__init__()
        self.net = EnsembleMLP(members, obs_dim, hidden, n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class ContinuousQ(nn.Module):
    """Q(s, a): obs [B, D], action [B, A] → [E, B]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], members: int = 2):
        super().__init__()
        self.net = EnsembleMLP(members, obs_dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, action], dim=-1)).squeeze(-1)

    def first(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q₁(s, a) alone [B], the member an actor loss reads (half the work of ``forward``)."""
        return self.net.members[0](torch.cat([obs, action], dim=-1)).squeeze(-1)


class ValueNet(nn.Module):
    """V(s): obs [B, D] → [B]."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class CategoricalPolicy(nn.Module):
    """π(·|s) as logits: obs [B, D] → [B, A]."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)

    def log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """log π(a|s) for every action, [B, A]."""
        return F.log_softmax(self(obs), dim=-1)


class SquashedGaussianPolicy(nn.Module):
    """a = tanh(u), u ~ N(μ(s), σ(s)²): a density on (-1, 1)^A with an exact log-probability,

    log π(a|s) = Σ_i [log N(u_i; μ_i, σ_i) − log(1 − tanh(u_i)²)]  (SAC, Haarnoja 2018, App. C).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, 2 * act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def rsample(
        self, obs: torch.Tensor, generator: torch.Generator | None = None, n: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised samples and their log-densities: a [B, A], log π [B]; with ``n``,
        n draws per state from one forward pass: a [B, n, A], log π [B, n]."""
        mean, log_std = self(obs)
        if n is not None:
            mean, log_std = mean.unsqueeze(1), log_std.unsqueeze(1)
            shape = (obs.shape[0], n, mean.shape[-1])
        else:
            shape = mean.shape
        noise = torch.randn(shape, generator=generator, dtype=mean.dtype)
        u = mean + log_std.exp() * noise
        return torch.tanh(u), _squashed_log_prob(u, noise, log_std)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log π(a|s) [B] of given actions in (-1, 1) (clipped away from ±1 for atanh)."""
        mean, log_std = self(obs)
        u = torch.atanh(action.clamp(-1 + ATANH_EPS, 1 - ATANH_EPS))
        return _squashed_log_prob(u, (u - mean) / log_std.exp(), log_std)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """tanh(μ(s)): the action a deterministic deployment takes."""
        return torch.tanh(self(obs)[0])


def _squashed_log_prob(u: torch.Tensor, z: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    gaussian = -0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))  # log(1 - tanh(u)^2), stable
    return (gaussian - log_det).sum(-1)


class DeterministicPolicy(SquashedGaussianPolicy):
    """a = tanh(f(s)), TD3's actor. Its stochastic form adds N(0, σ²) to f(s) before the tanh
    with σ fixed (a buffer, saved with the weights), so it has the density that importance
    weights need; ``mode`` is the deterministic action."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], exploration_std: float = 0.1
    ) -> None:
        nn.Module.__init__(self)
        self.net = mlp(obs_dim, hidden, act_dim)
        self.register_buffer("log_std", torch.full((act_dim,), math.log(exploration_std)))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.net(obs)
        return mean, self.log_std.expand_as(mean)


class BatchConstrainedQ(nn.Module):
    """Discrete BCQ's Q(s, ·) with the actions its behaviour model G finds unlikely removed:
    obs [B, D] → [1, B, A], −inf where G(a|s)/max_a′ G(a′|s) < threshold (a buffer)."""

    def __init__(
        self, obs_dim: int, n_actions: int, hidden: tuple[int, ...], threshold: float = 0.3
    ) -> None:
        super().__init__()
        self.q = DiscreteQ(obs_dim, n_actions, hidden)
        self.behaviour = CategoricalPolicy(obs_dim, n_actions, hidden)
        self.register_buffer("threshold", torch.tensor(float(threshold)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        allowed = bcq_allowed(self.behaviour.log_probs(obs), float(self.threshold))
        return self.q(obs).masked_fill(~allowed, float("-inf"))


LATENT_CLIP = 0.5  # BCQ samples its VAE's latents from N(0, I) clipped to ±0.5
VAE_LOG_STD_MIN, VAE_LOG_STD_MAX = -4.0, 15.0


class ConditionalVAE(nn.Module):
    """Generative model of the logged actions given the state: the encoder maps (s, a) to
    N(μ, σ²) over z, the decoder maps (s, z) to tanh(·) in the action box."""

    def __init__(self, obs_dim: int, act_dim: int, latent_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.latent_dim = latent_dim
        self.encoder = mlp(obs_dim + act_dim, hidden, 2 * latent_dim)
        self.decoder = mlp(obs_dim + latent_dim, hidden, act_dim)

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reconstruction [B, A], μ and log σ [B, latent] of (s, a)."""
        mean, log_std = self.encoder(torch.cat([obs, action], -1)).chunk(2, -1)
        log_std = log_std.clamp(VAE_LOG_STD_MIN, VAE_LOG_STD_MAX)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return self.decode(obs, mean + log_std.exp() * noise), mean, log_std

    def decode(self, obs: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.decoder(torch.cat([obs, latent], -1)))

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions decoded from clipped N(0, I) latents, one per row of ``obs``."""
        shape = (obs.shape[0], self.latent_dim)
        z = torch.randn(shape, generator=generator).clamp(-LATENT_CLIP, LATENT_CLIP)
        return self.decode(obs, z)


class Perturbation(nn.Module):
    """ξ(s, a) = Φ·tanh(f(s, a)); returns clip(a + ξ(s, a), −1, 1), Φ a buffer."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], phi: float = 0.05):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, hidden, act_dim)
        self.register_buffer("phi", torch.tensor(float(phi)))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        xi = self.phi * torch.tanh(self.net(torch.cat([obs, action], -1)))
        return (action + xi).clamp(-1.0, 1.0)


class BatchConstrainedActor(SquashedGaussianPolicy):
    """Continuous BCQ's policy: decode K fixed latents (drawn once, clipped, a buffer) into
    proposals, perturb them, take the one Q₁ values most. Deterministic, so OPE can weigh it
    only in its stochastic form: N(atanh(a), σ²) before the tanh, σ fixed like TD3+BC's."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: tuple[int, ...],
        latent_dim: int,
        samples: int,
        exploration_std: float = 0.1,
    ) -> None:
        nn.Module.__init__(self)
        self.vae = ConditionalVAE(obs_dim, act_dim, latent_dim, hidden)
        self.perturbation = Perturbation(obs_dim, act_dim, hidden)
        self.q = ContinuousQ(obs_dim, act_dim, hidden, members=2)
        self.register_buffer("latents", torch.zeros(samples, latent_dim))
        self.register_buffer("log_std", torch.full((act_dim,), math.log(exploration_std)))

    def best_action(self, obs: torch.Tensor) -> torch.Tensor:
        """argmax_k Q₁(s, ã_k) over the perturbed proposals ã_k, [B, A]."""
        b, k = obs.shape[0], self.latents.shape[0]
        rows = obs.repeat_interleave(k, 0)
        proposals = self.perturbation(rows, self.vae.decode(rows, self.latents.repeat(b, 1)))
        q = self.q.first(rows, proposals).view(b, k)
        best = q.argmax(-1)
        return proposals.view(b, k, -1)[torch.arange(b), best]

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        action = self.best_action(obs).clamp(-1 + ATANH_EPS, 1 - ATANH_EPS)
        mean = torch.atanh(action)
        return mean, self.log_std.expand_as(mean)


class LagrangianQ(nn.Module):
    """Constrained discrete CQL's networks: Q_r(s, ·) of the reward, Q_c(s, ·) of each of K
    costs, and their multipliers μ (a buffer). ``forward`` gives the Lagrangian scores
    Q_r − Σ μ_k Q_ck as [1, B, A], the shape of ``DiscreteQ``'s, so the greedy policy acts on
    them like any Q network's."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...], costs: int) -> None:
        super().__init__()
        self.n_actions, self.costs = n_actions, costs
        self.reward = DiscreteQ(obs_dim, n_actions, hidden)
        self.cost = DiscreteQ(obs_dim, n_actions * costs, hidden)
        self.register_buffer("multipliers", torch.zeros(costs))

    def values(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Q_r [B, A] and Q_c [B, K, A]."""
        cost = self.cost(obs)[0].view(obs.shape[0], self.costs, self.n_actions)
        return self.reward(obs)[0], cost

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        q_reward, q_cost = self.values(obs)
        return lagrangian_scores(q_reward, q_cost, self.multipliers).unsqueeze(0)

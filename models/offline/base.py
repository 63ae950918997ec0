"""What every offline algorithm shares: its modules and optimisers as named state, an optimiser
step that computes only the gradients it needs, and Polyak target updates."""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from collections.abc import Iterable

import torch
from torch import nn

from models.distributed import average
from models.offline.data import ActionSpace
from models.offline.replay import Batch


class OfflineAlgorithm(ABC):
    """Base of BC, CQL and IQL. Subclasses register modules/optimisers and define ``update``.

    ``modules`` and ``optimizers`` are the complete training state together with
    ``generator`` (batch sampling and policy noise), so a checkpoint of the three resumes
    bit-for-bit. ``policy_module`` names the kind of network the exported policy is ('q' or
    'actor'), and ``policy_source`` the module whose weights it takes (default: the module of
    that name).
    """

    name: str = ""
    policy_module: str = ""
    policy_source: str = ""

    def exported_module(self) -> nn.Module:
        """The module whose weights the exported policy and the snapshots copy."""
        return self.modules[self.policy_source or self.policy_module]

    def __init__(self, obs_dim: int, space: ActionSpace, generator: torch.Generator) -> None:
        self.obs_dim = obs_dim
        self.space = space
        self.generator = generator
        self.modules: dict[str, nn.Module] = {}
        self.optimizers: dict[str, torch.optim.Optimizer] = {}

    @abstractmethod
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One gradient step; returns detached scalar metrics under stable names."""

    def add_module(self, name: str, module: nn.Module) -> nn.Module:
        self.modules[name] = module
        return module

    def add_target(self, name: str, online: nn.Module) -> nn.Module:
        """A frozen copy of ``online`` that only Polyak updates move."""
        target = copy.deepcopy(online).requires_grad_(False)
        self.modules[name] = target
        return target

    def add_optimizer(self, name: str, params: Iterable[torch.Tensor], lr: float, **kw) -> None:
        self.optimizers[name] = torch.optim.Adam(list(params), lr=lr, foreach=True, **kw)


def optimise(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """Step ``optimizer`` on ∂loss/∂(its parameters) only.

    ``autograd.grad`` skips the weight gradients of modules the loss merely passes through (the
    critic under an actor loss), which ``loss.backward()`` would compute and throw away.
    """
    params = [p for group in optimizer.param_groups for p in group["params"]]
    grads = list(torch.autograd.grad(loss, params))
    average(grads)  # data-parallel workers: the gradient of the whole batch
    for p, g in zip(params, grads, strict=True):
        p.grad = g
    optimizer.step()


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """θ⁻ ← (1 − τ)·θ⁻ + τ·θ."""
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)

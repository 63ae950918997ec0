"""Gymnasium environment for the show/stay-silent decision of the coding assistant."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pipeline.config import RewardSpec, SimulateConfig
from pipeline.simulate.world import (
    ACTIONS,
    OBS_DIM,
    TASK_TYPES,
    CodingAssistantWorld,
)

ENV_ID = "rlpipe/CodingAssistant-v0"


class CodingAssistantEnv(gym.Env):
    """One session per episode; the dynamics are the world's, so rollouts here have the same
    distribution as the simulated logs and as :meth:`CodingAssistantWorld.true_value`.

    Episodes end with ``terminated`` when the user leaves or the session reaches
    ``max_steps``; they are never truncated by the environment itself.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        world: CodingAssistantWorld | None = None,
        config: SimulateConfig | None = None,
        reward: RewardSpec | None = None,
    ) -> None:
        self.world = world or CodingAssistantWorld(config, reward)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._state: tuple[np.ndarray, ...] | None = None
        self._t = 0

    def _obs(self) -> np.ndarray:
        users, tasks, fatigue, ctx = self._state
        return self.world.observe(users, tasks, np.array([self._t]), fatigue, ctx)[0]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        users, tasks = self.world.sample_initial(1, self.np_random)
        ctx = self.world.sample_contexts(tasks, self.np_random)
        self._state = (users, tasks, np.zeros(1, dtype=np.int64), ctx)
        self._t = 0
        info = {"user": int(users[0]), "task_type": TASK_TYPES[int(tasks[0])]}
        return self._obs(), info

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(int(action)):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        users, tasks, fatigue, ctx = self._state
        draw = self.world.sample_step(
            users, tasks, fatigue, ctx, np.array([int(action)]), self.np_random
        )
        self._t += 1
        terminated = bool(draw.leaves[0]) or self._t >= self.world.horizon
        next_ctx = self.world.sample_contexts(tasks, self.np_random)
        self._state = (users, tasks, draw.next_fatigue, next_ctx)
        info = {
            "accepted": bool(draw.accepted[0]),
            "components": {k: float(v[0]) for k, v in draw.components.items()},
        }
        return self._obs(), float(draw.reward[0]), terminated, False, info


gym.register(id=ENV_ID, entry_point="pipeline.simulate.env:CodingAssistantEnv")

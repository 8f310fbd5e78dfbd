"""``gymnasium.make("infogail_trl/Circles-v0")``: the circles task for users outside TorchRL."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from infogail_trl.envs.circles import HISTORY, CirclesEnv

__all__ = ["CirclesGymEnv", "register_envs", "GYM_ID"]

GYM_ID = "infogail_trl/Circles-v0"


class CirclesGymEnv(gym.Env):
    """A single circles environment with the gymnasium API (wraps :class:`CirclesEnv`).

    Example:
        >>> import gymnasium as gym
        >>> import infogail_trl.envs  # registers the id
        >>> env = gym.make("infogail_trl/Circles-v0", horizon=8)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape
        (10,)
    """

    metadata = {"render_modes": []}

    def __init__(self, *, horizon: int = 128, speed: float = 0.02, start_noise: float = 0.0):
        self._env = CirclesEnv(batch_size=1, horizon=horizon, speed=speed, start_noise=start_noise)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2 * HISTORY,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._td = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        self._td = self._env.reset()
        return self._td["observation"][0].numpy().astype(np.float32), {}

    def step(self, action):
        if self._td is None:
            raise RuntimeError("CirclesGymEnv: call reset() before step()")
        action = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1, 2)
        self._td.set("action", action)
        out = self._env.step(self._td)["next"]
        self._td = out.clone()
        obs = out["observation"][0].numpy().astype(np.float32)
        return (
            obs,
            float(out["reward"][0, 0]),
            bool(out["terminated"][0, 0]),
            bool(out["truncated"][0, 0]),
            {},
        )


def register_envs() -> None:
    """Register ``infogail_trl/Circles-v0`` with gymnasium (idempotent)."""
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point=CirclesGymEnv, disable_env_checker=False)

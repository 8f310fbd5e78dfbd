"""``gymnasium.make("infogail_trl/Circles-v0")`` (and the driving ids) for users outside TorchRL."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from infogail_trl.envs.circles import HISTORY, CirclesEnv

__all__ = ["CirclesGymEnv", "register_envs", "GYM_ID", "DRIVING_GYM_IDS"]

GYM_ID = "infogail_trl/Circles-v0"
#: The driving scenarios' gymnasium ids (``infogail_trl.envs.driving.GYM_IDS``, kept here so
#: that registering them does not import highway-env).
DRIVING_GYM_IDS = {
    "pass": "infogail_trl/Pass-v0",
    "turn": "infogail_trl/Turn-v0",
    "traffic": "infogail_trl/Traffic-v0",
}
_CLASSES = {"pass": "PassEnv", "turn": "TurnEnv", "traffic": "TrafficEnv"}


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
    """Register ``infogail_trl/Circles-v0`` and the driving scenarios (idempotent).

    The driving ids (``infogail_trl/Pass-v0``, ``Turn-v0``, ``Traffic-v0``) point at
    :mod:`infogail_trl.envs.driving` by string, so highway-env is imported only when one is made.
    """
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point=CirclesGymEnv, disable_env_checker=False)
    for name, env_id in DRIVING_GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"infogail_trl.envs.driving:{_CLASSES[name]}")

"""The paper's synthetic 2D task (section 4.1): move at constant speed by choosing a direction.

The state is the agent's last five positions (t-4 ... t, oldest first), flattened to 10 floats.
The action is a 2-D direction; it is normalised to unit length and the agent moves ``speed``
along it. Episodes have a fixed horizon. All ``batch_size`` environments are stepped as one
tensor operation.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["CirclesEnv", "HISTORY"]

HISTORY = 5


class CirclesEnv(EnvBase):
    """Batched, torch-native environment of the three-circles task.

    Args:
        batch_size: number of environments stepped together (an int or a shape of one dim).
        horizon: steps per episode; the episode is truncated after it.
        speed: distance travelled per step.
        start_noise: std of the Gaussian noise on the start position (the origin).
        device: torch device of every tensor.
        seed: seed of the environment's own generator (start-position noise).

    Example:
        >>> from infogail_trl.envs import CirclesEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = CirclesEnv(batch_size=4, horizon=16, seed=0)
        >>> check_env_specs(env)
        >>> env.rollout(16)["observation"].shape
        torch.Size([4, 16, 10])
    """

    _has_dynamic_specs = False

    def __init__(
        self,
        *,
        batch_size: int | tuple[int, ...] | torch.Size = 1,
        horizon: int = 128,
        speed: float = 0.02,
        start_noise: float = 0.0,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        batch_size = torch.Size(batch_size)
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"CirclesEnv: batch_size must be one positive dim, got {batch_size}")
        if horizon < 1:
            raise ValueError(f"CirclesEnv: horizon must be >= 1, got {horizon}")
        if speed <= 0:
            raise ValueError(f"CirclesEnv: speed must be > 0, got {speed}")
        if start_noise < 0:
            raise ValueError(f"CirclesEnv: start_noise must be >= 0, got {start_noise}")
        super().__init__(device=device, batch_size=batch_size)
        self.horizon = int(horizon)
        self.speed = float(speed)
        self.start_noise = float(start_noise)
        n = batch_size[0]
        self._history = torch.zeros(n, HISTORY, 2, device=self.device)
        self._t = torch.zeros(n, dtype=torch.long, device=self.device)
        self._make_specs()
        self._generator = torch.Generator(device=self.device)
        self._set_seed(0 if seed is None else seed)

    def _make_specs(self) -> None:
        shape = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*shape, 2 * HISTORY), device=self.device),
            shape=shape,
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*shape, 2), device=self.device)
        self.reward_spec = Unbounded(shape=(*shape, 1), device=self.device)
        flag = Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=flag,
            terminated=flag.clone(),
            truncated=flag.clone(),
            shape=shape,
            device=self.device,
        )

    @property
    def generator(self) -> torch.Generator:
        """The generator of the start-position noise (its state is part of a checkpoint)."""
        return self._generator

    def _set_seed(self, seed: int | None) -> int | None:
        self._generator.manual_seed(0 if seed is None else int(seed))
        return seed

    def _observation(self) -> torch.Tensor:
        return self._history.reshape(self._history.shape[0], 2 * HISTORY).clone()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        if tensordict is not None and "_reset" in tensordict.keys():  # noqa: SIM118
            mask = tensordict.get("_reset").reshape(n)
        else:
            mask = torch.ones(n, dtype=torch.bool, device=self.device)
        start = self.start_noise * torch.randn(
            n, 1, 2, generator=self._generator, device=self.device
        )
        self._history = torch.where(mask[:, None, None], start.expand(n, HISTORY, 2), self._history)
        self._t = torch.where(mask, torch.zeros_like(self._t), self._t)
        done = torch.zeros(n, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=self._observation(),
            done=done,
            terminated=done.clone(),
            truncated=done.clone(),
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        norm = action.norm(dim=-1, keepdim=True)
        # A zero action keeps the previous heading (or +x at the start): speed stays constant.
        heading = self._history[:, -1] - self._history[:, -2]
        fallback = torch.where(
            heading.norm(dim=-1, keepdim=True) > 0,
            heading,
            torch.tensor([1.0, 0.0], device=self.device).expand_as(heading),
        )
        direction = torch.where(norm > 1e-8, action, fallback)
        direction = direction / direction.norm(dim=-1, keepdim=True)
        position = self._history[:, -1] + self.speed * direction
        self._history = torch.cat([self._history[:, 1:], position[:, None]], dim=1)
        self._t = self._t + 1
        truncated = (self._t >= self.horizon)[:, None]
        terminated = torch.zeros_like(truncated)
        return TensorDict(
            observation=self._observation(),
            reward=torch.zeros(self.batch_size[0], 1, device=self.device),
            done=truncated | terminated,
            terminated=terminated,
            truncated=truncated,
            batch_size=self.batch_size,
            device=self.device,
        )

    def positions(self, observation: torch.Tensor) -> torch.Tensor:
        """The current position (x, y) of an observation (or a batch of them)."""
        return observation[..., -2:]

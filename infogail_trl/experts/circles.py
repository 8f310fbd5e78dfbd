"""A stochastic three-mode expert for :class:`~infogail_trl.envs.CirclesEnv`.

Each mode follows a circle through the origin (the paper's Figure 2, panel a): the expert heads
along the circle's tangent, corrects towards the circle's radius, and adds Gaussian noise to the
heading. The true mode is written under ``mode``: it is for evaluation only and no model reads it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from infogail_trl.envs.circles import CirclesEnv

__all__ = ["CircleMode", "CirclesExpert", "DEFAULT_CIRCLE_MODES", "collect_circles_demos"]


@dataclass(frozen=True)
class CircleMode:
    """One expert mode: a circle of ``radius`` centred at ``(0, centre_y)``, run in ``turn``.

    ``turn`` is +1 for counter-clockwise, -1 for clockwise. A circle through the origin has
    ``abs(centre_y) == radius``.
    """

    name: str
    centre_y: float
    radius: float
    turn: int


DEFAULT_CIRCLE_MODES: tuple[CircleMode, ...] = (
    CircleMode("small_left", centre_y=0.2, radius=0.2, turn=1),
    CircleMode("small_right", centre_y=-0.2, radius=0.2, turn=-1),
    CircleMode("large_left", centre_y=0.4, radius=0.4, turn=1),
)


class CirclesExpert(TensorDictModuleBase):
    """Scripted expert: reads ``observation`` and ``mode``, writes a unit-length ``action``.

    Args:
        modes: the circles, one per mode label ``0 .. len(modes) - 1``.
        heading_noise: std (radians) of the Gaussian noise added to the heading.
        gain: strength of the pull back to the circle (per unit of relative radial error).
        seed: seed of the expert's own noise generator.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.experts import CirclesExpert
        >>> expert = CirclesExpert(seed=0)
        >>> td = TensorDict(observation=torch.zeros(3, 10), mode=torch.arange(3), batch_size=[3])
        >>> torch.allclose(expert(td)["action"].norm(dim=-1), torch.ones(3))
        True
    """

    in_keys = ["observation", "mode"]
    out_keys = ["action"]

    def __init__(
        self,
        *,
        modes: tuple[CircleMode, ...] = DEFAULT_CIRCLE_MODES,
        heading_noise: float = 0.1,
        gain: float = 2.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if not modes:
            raise ValueError("CirclesExpert: at least one mode is needed")
        for m in modes:
            if m.radius <= 0 or m.turn not in (-1, 1):
                raise ValueError(f"CirclesExpert: bad mode {m} (radius > 0, turn in {{-1, 1}})")
        self.modes = tuple(modes)
        self.heading_noise = float(heading_noise)
        self.gain = float(gain)
        self.register_buffer("centres", torch.tensor([[0.0, m.centre_y] for m in modes]))
        self.register_buffer("radii", torch.tensor([m.radius for m in modes]))
        self.register_buffer("turns", torch.tensor([float(m.turn) for m in modes]))
        self._generator = torch.Generator()
        self._generator.manual_seed(seed)

    @property
    def num_modes(self) -> int:
        return len(self.modes)

    def direction(self, position: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
        """Noise-free heading (unit vector) of ``mode`` at ``position`` (``[..., 2]``)."""
        mode = mode.long()
        if mode.numel() and (mode.min() < 0 or mode.max() >= self.num_modes):
            raise ValueError(
                f"CirclesExpert: mode labels must lie in [0, {self.num_modes - 1}], "
                f"got values in [{int(mode.min())}, {int(mode.max())}]"
            )
        centre, radius, turn = self.centres[mode], self.radii[mode], self.turns[mode]
        offset = position - centre
        dist = offset.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        radial = offset / dist
        tangent = turn[..., None] * torch.stack([-radial[..., 1], radial[..., 0]], dim=-1)
        pull = self.gain * (radius[..., None] - dist) / radius[..., None]
        heading = tangent + pull * radial
        return heading / heading.norm(dim=-1, keepdim=True)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        if obs.shape[-1] % 2:
            raise ValueError(
                f"CirclesExpert: 'observation' must hold (x, y) pairs, got shape {tuple(obs.shape)}"
            )
        mode = tensordict.get("mode")
        if mode.shape != obs.shape[:-1]:
            mode = mode.reshape(obs.shape[:-1])
        heading = self.direction(obs[..., -2:], mode)
        angle = torch.atan2(heading[..., 1], heading[..., 0])
        noise = torch.randn(angle.shape, generator=self._generator).to(angle.device)
        angle = angle + self.heading_noise * noise
        tensordict.set("action", torch.stack([angle.cos(), angle.sin()], dim=-1))
        return tensordict


def collect_circles_demos(
    *,
    episodes_per_mode: int = 20,
    horizon: int = 128,
    speed: float = 0.02,
    expert: CirclesExpert | None = None,
    seed: int = 0,
) -> TensorDict:
    """Roll out the expert, ``episodes_per_mode`` episodes of each mode, in one batched env.

    Returns a TensorDict of shape ``[episodes, horizon]`` with ``observation``, ``action``,
    ``mode`` and the usual ``next`` entries (as ``EnvBase.rollout`` writes them).

    Example:
        >>> from infogail_trl.experts import collect_circles_demos
        >>> demos = collect_circles_demos(episodes_per_mode=2, horizon=32)
        >>> demos.shape, demos["mode"][:, 0].tolist()
        (torch.Size([6, 32]), [0, 0, 1, 1, 2, 2])
    """
    expert = expert if expert is not None else CirclesExpert(seed=seed)
    n = episodes_per_mode * expert.num_modes
    if n < 1:
        raise ValueError(f"collect_circles_demos: episodes_per_mode must be >= 1, got {n}")
    env = CirclesEnv(batch_size=n, horizon=horizon, speed=speed, seed=seed)
    mode = torch.arange(expert.num_modes).repeat_interleave(episodes_per_mode)

    def policy(td: TensorDictBase) -> TensorDictBase:
        td.set("mode", mode)
        return expert(td)

    with torch.no_grad():
        return env.rollout(horizon, policy=policy, break_when_any_done=False)


def circle_steps_per_loop(mode: CircleMode, speed: float) -> int:
    """How many steps one loop of ``mode`` takes at ``speed``."""
    return math.ceil(2 * math.pi * mode.radius / speed)

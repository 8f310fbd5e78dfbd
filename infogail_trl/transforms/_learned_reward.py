"""Shared mechanics of the reward transforms: score (s, a), write into ``("next", "reward")``."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs.transforms import Transform

__all__ = ["RewardTermTransform"]


class RewardTermTransform(Transform):
    """Base of the transforms that add (or set) a computed term to the reward.

    Subclasses implement :meth:`term`, computed from the tensordict holding ``(s, a, c)`` (and the
    next tensordict, where the env's reward is); the
    result (shape ``[..., 1]``) is written to the ``reward_key`` of the *next* tensordict. The
    environment's own reward is kept, the first time any such transform touches a step, under
    ``env_reward_key`` so that reward augmentation can use it later.

    Inside an env the term is computed in ``_step`` (it needs the action); on a collected batch
    (``transform(batch)``) it reads the root entries and writes into ``batch["next"]``.
    """

    replace: bool = False

    def __init__(
        self,
        *,
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
    ) -> None:
        super().__init__(in_keys=[], out_keys=[reward_key])
        self.reward_key = reward_key
        self.env_reward_key = env_reward_key

    def term(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _write(self, inputs: TensorDictBase, next_td: TensorDictBase) -> None:
        if self.reward_key not in next_td.keys(include_nested=True):
            raise KeyError(
                f"{type(self).__name__}: no reward under {self.reward_key!r} in the next "
                f"tensordict (keys: {sorted(map(str, next_td.keys(True, True)))})"
            )
        reward = next_td.get(self.reward_key)
        keep_env_reward = self.env_reward_key not in next_td.keys(include_nested=True)
        scored = next_td
        if keep_env_reward:
            # Kept on a shallow copy first, so that a failing term leaves the batch untouched.
            scored = next_td.clone(False).set(self.env_reward_key, reward.clone())
        with torch.no_grad():
            term = self.term(inputs, scored).to(reward.dtype)
        if term.shape != reward.shape:
            term = term.reshape(reward.shape)
        if keep_env_reward:
            next_td.set(self.env_reward_key, scored.get(self.env_reward_key))
        next_td.set(self.reward_key, term if self.replace else reward + term)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._write(tensordict, next_tensordict)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Apply to a collected batch: reads ``(s, a, c)`` at the root, writes ``next/reward``."""
        next_td = tensordict.get("next", None)
        if next_td is None:
            raise KeyError(
                f"{type(self).__name__}: the batch has no 'next' entry; expected a collected "
                "batch with ('next', 'reward')"
            )
        self._write(tensordict, next_td)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        # Like RewardSum's episode reward: the kept env reward is an observation-like entry,
        # so reset states carry it too (zero: no reward has been received yet).
        # The parent holds the transforms *before* this one, so when this transform is the one
        # that adds the entry, its spec is the parent's reward spec (not an observation yet).
        if self.env_reward_key not in tensordict_reset.keys(True):
            parent = self.parent
            spec = None
            if parent is not None:
                spec = parent.full_observation_spec.get(self.env_reward_key, None)
                if spec is None:
                    spec = parent.full_reward_spec.get(self.reward_key, None)
            if spec is not None:
                tensordict_reset.set(self.env_reward_key, spec.zero())
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        # The env's own reward is kept next to the observations (not as a second reward key, so
        # collectors and value estimators see a single reward).
        if self.env_reward_key not in observation_spec.keys(True):
            reward_spec = self.parent.full_reward_spec[self.reward_key] if self.parent else None
            if reward_spec is not None:
                observation_spec[self.env_reward_key] = reward_spec.clone()
        return observation_spec

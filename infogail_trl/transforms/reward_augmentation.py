"""``RewardAugmentation``: adds lambda0 times the environment's own reward (paper, section 3.2)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from infogail_trl.transforms._learned_reward import RewardTermTransform

__all__ = ["RewardAugmentation"]


class RewardAugmentation(RewardTermTransform):
    """Adds ``coef * env_reward`` (``coef`` is the paper's lambda0) to the reward.

    The env's reward is read from ``("next", "env_reward")``, where the first reward transform
    keeps it; place this transform after :class:`CriticReward`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.transforms import RewardAugmentation
        >>> batch = TensorDict(next=TensorDict(reward=torch.ones(2, 1),
        ...                    env_reward=torch.full((2, 1), 3.0), batch_size=[2]), batch_size=[2])
        >>> RewardAugmentation(coef=0.5)(batch)["next", "reward"].flatten().tolist()
        [2.5, 2.5]
    """

    def __init__(
        self,
        *,
        coef: float,
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
    ) -> None:
        super().__init__(reward_key=reward_key, env_reward_key=env_reward_key)
        self.coef = float(coef)

    def term(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        return self.coef * next_tensordict.get(self.env_reward_key)

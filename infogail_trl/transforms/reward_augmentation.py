"""``RewardAugmentation``: lambda0 times the environment's own reward (paper, section 3.2)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from infogail_trl.transforms._learned_reward import TERMS_KEY, RewardTermTransform

__all__ = ["RewardAugmentation"]


class RewardAugmentation(RewardTermTransform):
    """The reward term ``coef * env_reward`` (``coef`` is the paper's lambda0).

    Writes ``("next", "reward_terms", "env")``; the env's reward is read from
    ``("next", "env_reward")`` where the first reward term keeps it (or from
    ``("next", "reward")`` if this is the first). It is the only way the env's reward enters the
    reward of :class:`CriticReward` and :class:`PosteriorReward`; the order of the terms does not
    matter (see :class:`CriticReward`).

    Args:
        coef: lambda0.
        term_key, reward_key, env_reward_key, terms_key: see :class:`CriticReward`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.transforms import RewardAugmentation
        >>> batch = TensorDict(next=TensorDict(reward=torch.ones(2, 1),
        ...                    reward_terms=TensorDict(critic=torch.full((2, 1), 2.0),
        ...                                            batch_size=[2]),
        ...                    env_reward=torch.full((2, 1), 3.0), batch_size=[2]), batch_size=[2])
        >>> RewardAugmentation(coef=0.5)(batch)["next", "reward"].flatten().tolist()
        [3.5, 3.5]
    """

    def __init__(
        self,
        *,
        coef: float,
        term_key: str = "env",
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
        terms_key: NestedKey = TERMS_KEY,
    ) -> None:
        super().__init__(
            term_key=term_key,
            reward_key=reward_key,
            env_reward_key=env_reward_key,
            terms_key=terms_key,
        )
        self.coef = float(coef)

    def term(self, tensordict: TensorDictBase, env_reward: torch.Tensor) -> torch.Tensor:
        return self.coef * env_reward

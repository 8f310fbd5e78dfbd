"""``CriticReward``: the imitation reward from the critic D(s, a)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from infogail_trl.transforms._learned_reward import RewardTermTransform

__all__ = ["CriticReward", "CONVENTIONS", "critic_reward"]

CONVENTIONS = ("wgan", "gan", "gan_logit")


def critic_reward(score: torch.Tensor, *, convention: str) -> torch.Tensor:
    """The reward of a critic ``score`` (higher where D says "generated", as the loss trains it).

    - ``"wgan"``: ``-D(s, a)``.
    - ``"gan"``: ``-log D(s, a)`` with ``D = sigmoid(score)`` the probability of "generated"
      (the paper's objective); it saturates where the critic is sure a pair is generated.
    - ``"gan_logit"``: ``log(1 - D) - log D = -score``, informative on both sides.
    """
    if convention == "wgan" or convention == "gan_logit":
        return -score
    if convention == "gan":
        return torch.nn.functional.softplus(-score)
    raise ValueError(
        f"critic_reward: unknown convention {convention!r}; expected one of {CONVENTIONS}"
    )


class CriticReward(RewardTermTransform):
    """Sets the reward to ``scale * r(D(s, a)) + offset``, r given by the critic ``convention``.

    The environment's own reward is kept under ``("next", "env_reward")`` for augmentation.

    Args:
        critic: a TensorDictModule reading (s, a) and writing one score per step (``[..., 1]``).
        convention: ``"wgan"`` (reward ``-D``), ``"gan"`` (reward ``-log D``) or
            ``"gan_logit"`` (reward ``log(1 - D) - log D``); see :func:`critic_reward`.
        scale, offset: affine map of the reward (the authors use e.g. ``2 + 0.1 D``).
        score_key: the critic's output key (default: its first out_key).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_critic
        >>> from infogail_trl.transforms import CriticReward
        >>> critic = make_critic(observation_dim=10, action_dim=2)
        >>> batch = TensorDict(observation=torch.randn(4, 10), action=torch.randn(4, 2),
        ...                    next=TensorDict(reward=torch.zeros(4, 1), batch_size=[4]),
        ...                    batch_size=[4])
        >>> CriticReward(critic)(batch)["next", "reward"].shape
        torch.Size([4, 1])
    """

    replace = True

    def __init__(
        self,
        critic: TensorDictModuleBase,
        *,
        convention: str = "wgan",
        scale: float = 1.0,
        offset: float = 0.0,
        score_key: NestedKey | None = None,
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
    ) -> None:
        if convention not in CONVENTIONS:
            raise ValueError(
                f"CriticReward: unknown convention {convention!r}; expected one of {CONVENTIONS}"
            )
        super().__init__(reward_key=reward_key, env_reward_key=env_reward_key)
        self.critic = critic
        self.convention = convention
        self.scale = float(scale)
        self.offset = float(offset)
        self.score_key = score_key if score_key is not None else critic.out_keys[0]

    def term(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        missing = [k for k in self.critic.in_keys if k not in tensordict.keys(True)]
        if missing:
            raise KeyError(f"CriticReward: the critic needs {missing}, absent from the tensordict")
        score = self.critic(tensordict.select(*self.critic.in_keys)).get(self.score_key)
        return self.scale * critic_reward(score, convention=self.convention) + self.offset

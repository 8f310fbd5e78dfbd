"""``PosteriorReward``: the InfoGAIL information term, lambda1 * log Q(c | s, a)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from infogail_trl.modules.posterior import Posterior
from infogail_trl.transforms._learned_reward import RewardTermTransform

__all__ = ["PosteriorReward"]


class PosteriorReward(RewardTermTransform):
    """Adds ``coef * log Q(c | s, a)`` to the reward (``coef`` is the paper's lambda1).

    Args:
        posterior: a :class:`~infogail_trl.modules.Posterior` (reads s, a; scores ``latent``).
        coef: lambda1; 0 turns InfoGAIL into the GAIL baseline.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_posterior
        >>> from infogail_trl.transforms import PosteriorReward
        >>> q = make_posterior(observation_dim=10, action_dim=2, latent_dim=3)
        >>> batch = TensorDict(observation=torch.randn(4, 10), action=torch.randn(4, 2),
        ...                    latent=torch.eye(3)[[0, 1, 2, 0]],
        ...                    next=TensorDict(reward=torch.zeros(4, 1), batch_size=[4]),
        ...                    batch_size=[4])
        >>> bool((PosteriorReward(q, coef=1.0)(batch)["next", "reward"] < 0).all())
        True
    """

    def __init__(
        self,
        posterior: Posterior,
        *,
        coef: float = 1.0,
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
    ) -> None:
        if not hasattr(posterior, "log_prob"):
            raise TypeError(
                f"PosteriorReward: the posterior must have a log_prob(td) method, got "
                f"{type(posterior).__name__}"
            )
        super().__init__(reward_key=reward_key, env_reward_key=env_reward_key)
        self.posterior = posterior
        self.coef = float(coef)

    def term(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        needed = [*self.posterior.in_keys, self.posterior.latent_key]
        missing = [k for k in needed if k not in tensordict.keys(True)]
        if missing:
            raise KeyError(
                f"PosteriorReward: the posterior needs {missing}, absent from the tensordict "
                f"(keys: {sorted(map(str, tensordict.keys(True, True)))})"
            )
        return self.coef * self.posterior.log_prob(tensordict).unsqueeze(-1)

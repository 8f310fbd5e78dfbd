"""``PosteriorReward``: the InfoGAIL information term, lambda1 * log Q(c | s, a)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from infogail_trl.modules.posterior import posterior_log_prob, resolve_posterior_keys
from infogail_trl.transforms._learned_reward import TERMS_KEY, RewardTermTransform

__all__ = ["PosteriorReward"]


class PosteriorReward(RewardTermTransform):
    """The reward term ``coef * log Q(c | s, a)`` (``coef`` is the paper's lambda1).

    Writes ``("next", "reward_terms", "info")`` and sets ``("next", "reward")`` to the sum of
    the reward terms present (see :class:`CriticReward`); any order of the terms gives the same
    reward.

    The posterior is any TensorDictModule; it is called on a copy of its ``in_keys`` and the code
    ``latent_key`` (so it may read the code itself), and writes one of:

    - ``logits_key`` (discrete codes): logits ``[..., K]`` for a ``K``-dim one-hot code ``c``;
      ``log Q(c | s, a) = sum(c * log_softmax(logits))``;
    - ``log_prob_key`` (e.g. continuous codes): ``log Q(c | s, a)`` itself, ``[...]`` or
      ``[..., 1]``.

    Exactly one of the two is used. Left unset, both come from the module (our
    :class:`~infogail_trl.modules.Posterior` says which it writes), else
    ``logits_key="posterior_logits"``. A key the module does not write is refused here; a
    missing input, a missing output or a wrong shape (e.g. 4 logits for a 3-dim code) raises on
    the first call, naming this transform, the module, the key and the expected shape.

    Args:
        posterior: a TensorDictModule, e.g. :func:`~infogail_trl.modules.make_posterior`.
        coef: lambda1; 0 turns InfoGAIL into the GAIL baseline.
        latent_key: the code c (default: the module's ``latent_key``, else ``"latent"``).
        logits_key, log_prob_key: what the module writes (see above).
        term_key, reward_key, env_reward_key, terms_key: see :class:`CriticReward`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from infogail_trl.transforms import PosteriorReward
        >>> class Q(torch.nn.Module):  # any network: (s, a) -> logits over 3 codes
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.net = torch.nn.Linear(12, 3)
        ...     def forward(self, observation, action):
        ...         return self.net(torch.cat([observation, action], -1))
        >>> q = TensorDictModule(Q(), in_keys=["observation", "action"], out_keys=["q_logits"])
        >>> batch = TensorDict(observation=torch.randn(4, 10), action=torch.randn(4, 2),
        ...                    latent=torch.eye(3)[[0, 1, 2, 0]],
        ...                    next=TensorDict(reward=torch.zeros(4, 1), batch_size=[4]),
        ...                    batch_size=[4])
        >>> out = PosteriorReward(q, coef=1.0, logits_key="q_logits")(batch)
        >>> bool((out["next", "reward"] < 0).all())  # log Q < 0
        True
    """

    def __init__(
        self,
        posterior: TensorDictModuleBase,
        *,
        coef: float = 1.0,
        latent_key: NestedKey | None = None,
        logits_key: NestedKey | None = None,
        log_prob_key: NestedKey | None = None,
        term_key: str = "info",
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
        terms_key: NestedKey = TERMS_KEY,
    ) -> None:
        keys = resolve_posterior_keys(
            posterior,
            latent_key=latent_key,
            logits_key=logits_key,
            log_prob_key=log_prob_key,
            owner="PosteriorReward",
        )
        super().__init__(
            term_key=term_key,
            reward_key=reward_key,
            env_reward_key=env_reward_key,
            terms_key=terms_key,
        )
        self.posterior = posterior
        self.coef = float(coef)
        self.latent_key, self.logits_key, self.log_prob_key = keys

    def term(self, tensordict: TensorDictBase, env_reward: torch.Tensor) -> torch.Tensor:
        log_q, _ = posterior_log_prob(
            self.posterior,
            tensordict,
            latent_key=self.latent_key,
            logits_key=self.logits_key,
            log_prob_key=self.log_prob_key,
            owner="PosteriorReward",
        )
        return self.coef * log_q.unsqueeze(-1)

"""``CriticReward``: the imitation reward from the critic D(s, a)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite

from infogail_trl.modules.posterior import describe_module
from infogail_trl.transforms._learned_reward import TERMS_KEY, RewardTermTransform, critic_score

__all__ = ["CONVENTIONS", "CriticReward", "critic_reward", "standardize"]

CONVENTIONS = ("wgan", "gan", "gan_logit")


def critic_reward(score: torch.Tensor, *, convention: str) -> torch.Tensor:
    """The reward of a critic ``score`` (higher where D says "generated", as the loss trains it).

    - ``"wgan"``: ``-D(s, a)``; valid for every critic loss (for a GAN critic, whose score is a
      logit, it is the same value as ``"gan_logit"``).
    - ``"gan"``: ``-log D(s, a)`` with ``D = sigmoid(score)`` the probability of "generated"
      (the paper's objective); it saturates where the critic is sure a pair is generated.
    - ``"gan_logit"``: ``log(1 - D) - log D = -score``, informative on both sides.

    ``"gan"`` and ``"gan_logit"`` read the score as a logit: they need a critic trained with the
    GAN loss (:func:`~infogail_trl.objectives.check_reward_pair` refuses the other pairs).

    Example:
        >>> import torch
        >>> from infogail_trl.transforms import critic_reward
        >>> critic_reward(torch.tensor([0.0]), convention="gan")  # -log sigmoid(0) = log 2
        tensor([0.6931])
    """
    if convention == "wgan" or convention == "gan_logit":
        return -score
    if convention == "gan":
        return torch.nn.functional.softplus(-score)
    raise ValueError(
        f"critic_reward: unknown convention {convention!r}; expected one of {CONVENTIONS}"
    )


def standardize(x: torch.Tensor, *, eps: float = 1e-8) -> torch.Tensor:
    """``(x - mean) / (std + eps)`` over all the elements of ``x`` (at least two).

    Example:
        >>> import torch
        >>> from infogail_trl.transforms.critic_reward import standardize
        >>> standardize(torch.tensor([1.0, 3.0])).tolist()
        [-0.7071067690849304, 0.7071067690849304]
    """
    if x.numel() < 2:
        raise ValueError(
            f"standardize: needs at least two values to standardise, got shape {tuple(x.shape)}"
        )
    return (x - x.mean()) / (x.std() + eps)


class CriticReward(RewardTermTransform):
    """The reward term ``scale * r(D(s, a)) + offset``, r given by the critic ``convention``.

    Writes ``("next", "reward_terms", "critic")`` and sets ``("next", "reward")`` to the sum of
    the reward terms present (see :mod:`infogail_trl.transforms._learned_reward`): with
    :class:`PosteriorReward` and :class:`RewardAugmentation`, in any order, the reward is
    ``scale * r(D) + offset + lambda1 log Q(c | s, a) + lambda0 env_reward``. The environment's
    own reward is kept under ``("next", "env_reward")`` and is not part of this term.

    Keys read: the critic's ``in_keys`` (e.g. ``observation``, ``action``) at the root; the
    critic writes ``score_key`` (its first out_key by default), one score per pair,
    ``[..., 1]``. A critic output of another shape, or a missing input, raises an error naming
    this transform, the critic, the key and the expected shape.

    Args:
        critic: a TensorDictModule reading (s, a) and writing one score per step (``[..., 1]``).
        convention: ``"wgan"`` (reward ``-D``), ``"gan"`` (reward ``-log D``) or
            ``"gan_logit"`` (reward ``log(1 - D) - log D``); see :func:`critic_reward`, and
            :func:`~infogail_trl.objectives.check_reward_pair` for the valid loss/reward pairs.
        scale, offset: affine map of the reward (the authors use e.g. ``2 + 0.1 D``: the
            constant is a "stay alive" reward).
        normalize: standardise ``r(D)`` over the batch *before* the affine map (so ``offset``
            stays the mean of the term). Only on collected batches: refused inside an env,
            whose steps are too few pairs to standardise over.
        score_key: the critic's output key (default: its first out_key).
        term_key, reward_key, env_reward_key, terms_key: where the term, the reward and the
            kept env reward are written (see the module docstring).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_critic
        >>> from infogail_trl.transforms import CriticReward
        >>> critic = make_critic(observation_dim=10, action_dim=2)
        >>> batch = TensorDict(observation=torch.randn(4, 10), action=torch.randn(4, 2),
        ...                    next=TensorDict(reward=torch.zeros(4, 1), batch_size=[4]),
        ...                    batch_size=[4])
        >>> out = CriticReward(critic, offset=2.0, normalize=True)(batch)
        >>> out["next", "reward"].shape, round(out["next", "reward"].mean().item(), 4)
        (torch.Size([4, 1]), 2.0)
    """

    def __init__(
        self,
        critic: TensorDictModuleBase,
        *,
        convention: str = "wgan",
        scale: float = 1.0,
        offset: float = 0.0,
        normalize: bool = False,
        score_key: NestedKey | None = None,
        term_key: str = "critic",
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
        terms_key: NestedKey = TERMS_KEY,
    ) -> None:
        if convention not in CONVENTIONS:
            raise ValueError(
                f"CriticReward: unknown convention {convention!r}; expected one of {CONVENTIONS}"
            )
        if not isinstance(critic, TensorDictModuleBase):
            raise TypeError(
                f"CriticReward: the critic must be a TensorDictModule, got {type(critic).__name__}"
            )
        score_key = score_key if score_key is not None else critic.out_keys[0]
        if unravel_key(score_key) not in [unravel_key(k) for k in critic.out_keys]:
            raise ValueError(
                f"CriticReward: the critic {describe_module(critic)} does not write "
                f"score_key={score_key!r}"
            )
        super().__init__(
            term_key=term_key,
            reward_key=reward_key,
            env_reward_key=env_reward_key,
            terms_key=terms_key,
        )
        self.critic = critic
        self.convention = convention
        self.scale = float(scale)
        self.offset = float(offset)
        self.normalize = bool(normalize)
        self.score_key = score_key

    def _refuse_in_env(self) -> None:
        if self.normalize:
            raise ValueError(
                "CriticReward(normalize=True) standardises r(D) over a collected batch; inside "
                "an env each step has only the env's batch of pairs: use normalize=False there "
                "and normalise when scoring the batch (transform(batch))"
            )

    def term(self, tensordict: TensorDictBase, env_reward: torch.Tensor) -> torch.Tensor:
        score = critic_score(
            self.critic, tensordict, score_key=self.score_key, owner="CriticReward"
        )
        r = critic_reward(score, convention=self.convention)
        if self.normalize:
            r = standardize(r)
        return self.scale * r + self.offset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._refuse_in_env()
        return super()._step(tensordict, next_tensordict)

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        self._refuse_in_env()
        return super().transform_output_spec(output_spec)

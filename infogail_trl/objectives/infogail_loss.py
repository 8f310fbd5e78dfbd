"""``InfoGAILLoss``: the critic loss and the posterior loss of InfoGAIL, composed."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from infogail_trl.objectives.critic_loss import CRITIC_LOSSES, CriticLoss
from infogail_trl.objectives.posterior_loss import PosteriorLoss

__all__ = ["CRITIC_LOSSES", "InfoGAILLoss"]


class InfoGAILLoss(LossModule):
    """The critic and posterior objectives of InfoGAIL (paper, Algorithm 2), in one LossModule.

    The composition of a :class:`~infogail_trl.objectives.CriticLoss` (:attr:`critic_objective`)
    and a :class:`~infogail_trl.objectives.PosteriorLoss` (:attr:`posterior_objective`); a
    trainer that steps D and Q on different batches calls those two directly.

    The input tensordict holds two sub-tensordicts, ``"generated"`` (with the code) and
    ``"expert"`` (rename them with :meth:`set_keys`): the critic loss reads both, the posterior
    loss the generated one. Outputs: ``loss_critic``, ``loss_posterior`` and the diagnostics of
    both (:attr:`out_keys`). ``latent_key``, ``logits_key`` and ``log_prob_key`` go to the
    posterior loss (see :class:`~infogail_trl.objectives.PosteriorLoss`); the keys of the parts
    are renamed on them (e.g. ``loss.critic_objective.set_keys(score=...)``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_critic, make_posterior
        >>> from infogail_trl.objectives import InfoGAILLoss
        >>> loss = InfoGAILLoss(make_critic(observation_dim=10, action_dim=2),
        ...                     make_posterior(observation_dim=10, action_dim=2, latent_dim=3))
        >>> gen = TensorDict(observation=torch.randn(8, 10), action=torch.randn(8, 2),
        ...                  latent=torch.eye(3)[torch.randint(3, (8,))], batch_size=[8])
        >>> exp = TensorDict(observation=torch.randn(8, 10), action=torch.randn(8, 2),
        ...                  batch_size=[8])
        >>> out = loss(TensorDict(generated=gen, expert=exp))
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_critic', 'loss_posterior']
        >>> ("generated", "latent") in loss.in_keys
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the loss; set with ``set_keys``.

        Attributes:
            generated: sub-tensordict of generated (policy) pairs, with the latent code.
            expert: sub-tensordict of expert pairs.
        """

        generated: NestedKey = "generated"
        expert: NestedKey = "expert"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        critic: TensorDictModuleBase,
        posterior: TensorDictModuleBase,
        *,
        critic_loss: str = "wgan",
        clip_value: float = 0.01,
        gp_coef: float = 10.0,
        posterior_coef: float = 1.0,
        latent_key: NestedKey | None = None,
        logits_key: NestedKey | None = None,
        log_prob_key: NestedKey | None = None,
    ) -> None:
        if critic_loss not in CRITIC_LOSSES:
            raise ValueError(
                f"InfoGAILLoss: unknown critic_loss {critic_loss!r}; "
                f"expected one of {CRITIC_LOSSES}"
            )
        if critic is posterior:
            raise ValueError("InfoGAILLoss: D and Q must be separate networks (paper, 3.3)")
        super().__init__()
        self.critic_objective = CriticLoss(
            critic, loss_type=critic_loss, clip_value=clip_value, gp_coef=gp_coef
        )
        self.posterior_objective = PosteriorLoss(
            posterior,
            latent_key=latent_key,
            logits_key=logits_key,
            log_prob_key=log_prob_key,
            coef=posterior_coef,
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        keys = {k: kwargs[k] for k in ("generated", "expert") if k in kwargs}
        if keys:
            self.critic_objective.set_keys(**keys)

    # Back-compatible attributes: the networks and options live on the two parts.
    @property
    def critic(self) -> TensorDictModuleBase:
        return self.critic_objective.critic

    @property
    def posterior(self) -> TensorDictModuleBase:
        return self.posterior_objective.posterior

    @property
    def critic_loss_type(self) -> str:
        return self.critic_objective.loss_type

    @property
    def clip_value(self) -> float:
        return self.critic_objective.clip_value

    @property
    def gp_coef(self) -> float:
        return self.critic_objective.gp_coef

    @property
    def posterior_coef(self) -> float:
        return self.posterior_objective.coef

    @property
    def score_key(self) -> NestedKey:
        return self.critic_objective.tensor_keys.score

    @property
    def in_keys(self) -> list[NestedKey]:
        """The critic's inputs under both sub-tensordicts, the posterior's under ``generated``."""
        keys = list(self.critic_objective.in_keys)
        generated = self.tensor_keys.generated
        for k in self.posterior_objective.in_keys:
            key = unravel_key((generated, k))
            if key not in keys:
                keys.append(key)
        return keys

    @property
    def out_keys(self) -> list[str]:
        return [*self.critic_objective.out_keys, *self.posterior_objective.out_keys]

    def score(self, td: TensorDictBase, *, what: str = "critic") -> torch.Tensor:
        """D(s, a), shape ``[..., 1]`` (``what`` names the batch in error messages)."""
        return self.critic_objective.score(td, what=what)

    def critic_loss(self, generated: TensorDictBase, expert: TensorDictBase) -> TensorDictBase:
        """The critic objective on one generated and one expert minibatch."""
        keys = self.critic_objective.tensor_keys
        td = TensorDict()
        td.set(keys.generated, generated)
        td.set(keys.expert, expert)
        return self.critic_objective(td)

    def gradient_penalty(self, generated: TensorDictBase, expert: TensorDictBase) -> torch.Tensor:
        """The WGAN-GP penalty (see :meth:`CriticLoss.gradient_penalty`)."""
        return self.critic_objective.gradient_penalty(generated, expert)

    def clip_critic_weights(self) -> None:
        """Clip every critic parameter to ``[-clip_value, clip_value]`` (WGAN)."""
        self.critic_objective.clip_weights()

    def posterior_loss(self, generated: TensorDictBase) -> TensorDictBase:
        """``-E[log Q(c | s, a)]`` on generated pairs (their code is known)."""
        return self.posterior_objective(generated)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_critic``, ``loss_posterior`` and diagnostics of a generated + expert batch."""
        out = self.critic_objective(tensordict)
        # The critic loss has checked that both sub-tensordicts are there.
        out.update(self.posterior_objective(tensordict.get(self.tensor_keys.generated)))
        return out

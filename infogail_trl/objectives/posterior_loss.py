"""``PosteriorLoss``: ``-E_pi[log Q(c | s, a)]`` on generated pairs, as a LossModule."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from infogail_trl.modules.posterior import (
    DEFAULT_LOGITS_KEY,
    posterior_log_prob,
    resolve_posterior_keys,
)

__all__ = ["PosteriorLoss"]


class PosteriorLoss(LossModule):
    """The posterior objective of InfoGAIL: ``-coef * E[log Q(c | s, a)]`` on generated pairs.

    Input (:meth:`forward`): a tensordict of generated pairs (any batch shape) whose code is
    known, e.g. a replay-buffer sample or ``batch["generated"]``: it holds the posterior's
    ``in_keys`` and the code ``latent``. The posterior is any TensorDictModule, scored exactly as
    :class:`~infogail_trl.transforms.PosteriorReward` scores it (one shared function,
    :func:`~infogail_trl.modules.posterior.posterior_log_prob`): it writes logits under
    ``logits`` (discrete codes) or ``log Q(c | s, a)`` under ``log_prob`` (when that key is set,
    it is the one used). Keys not given come from the module (as on
    :class:`~infogail_trl.modules.Posterior`), else ``latent="latent"``,
    ``logits="posterior_logits"``; rename with ``set_keys(latent=..., logits=..., log_prob=...)``.

    Outputs (:attr:`out_keys`): ``loss_posterior``, and ``posterior_accuracy`` (the fraction of
    pairs whose code is the argmax of the logits, detached) for logits.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_posterior
        >>> from infogail_trl.objectives import PosteriorLoss
        >>> loss = PosteriorLoss(make_posterior(observation_dim=10, action_dim=2, latent_dim=3))
        >>> gen = TensorDict(observation=torch.randn(8, 10), action=torch.randn(8, 2),
        ...                  latent=torch.eye(3)[torch.randint(3, (8,))], batch_size=[8])
        >>> out = loss(gen)
        >>> loss.in_keys, loss.out_keys
        (['observation', 'action', 'latent'], ['loss_posterior', 'posterior_accuracy'])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the loss; set with ``set_keys``.

        Attributes:
            latent: the code c of each generated pair.
            logits: the posterior's logits over discrete codes (used unless ``log_prob`` is set).
            log_prob: the posterior's own log Q(c | s, a) (``None``: logits are used).
        """

        latent: NestedKey = "latent"
        logits: NestedKey = DEFAULT_LOGITS_KEY
        log_prob: NestedKey | None = None

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        posterior: TensorDictModuleBase,
        *,
        latent_key: NestedKey | None = None,
        logits_key: NestedKey | None = None,
        log_prob_key: NestedKey | None = None,
        coef: float = 1.0,
    ) -> None:
        latent_key, logits_key, log_prob_key = resolve_posterior_keys(
            posterior,
            latent_key=latent_key,
            logits_key=logits_key,
            log_prob_key=log_prob_key,
            owner="PosteriorLoss",
        )
        super().__init__()
        self.posterior = posterior
        self.coef = float(coef)
        self.set_keys(latent=latent_key, logits=logits_key, log_prob=log_prob_key)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """The posterior's inputs and the code."""
        keys = [unravel_key(k) for k in self.posterior.in_keys]
        latent = unravel_key(self.tensor_keys.latent)
        return keys if latent in keys else [*keys, latent]

    @property
    def out_keys(self) -> list[str]:
        if self.tensor_keys.log_prob is None:
            return ["loss_posterior", "posterior_accuracy"]
        return ["loss_posterior"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_posterior`` (and ``posterior_accuracy``) of a batch of generated pairs."""
        keys = self.tensor_keys
        log_q, outputs = posterior_log_prob(
            self.posterior,
            tensordict,
            latent_key=keys.latent,
            logits_key=keys.logits,
            log_prob_key=keys.log_prob,
            owner="PosteriorLoss",
        )
        out = TensorDict(loss_posterior=-self.coef * log_q.mean())
        if keys.log_prob is None:
            hit = outputs.get(keys.logits).argmax(-1) == outputs.get(keys.latent).argmax(-1)
            out.set("posterior_accuracy", hit.float().mean())
        return out

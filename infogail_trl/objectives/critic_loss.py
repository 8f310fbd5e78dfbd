"""``CriticLoss``: the InfoGAIL critic objective (WGAN + clipping, WGAN-GP, GAN) as a LossModule."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from infogail_trl.modules.networks import scale_uint8
from infogail_trl.modules.posterior import InputKeyError, module_inputs
from infogail_trl.transforms._learned_reward import critic_score
from infogail_trl.transforms.critic_reward import CONVENTIONS

__all__ = ["CRITIC_LOSSES", "CriticLoss", "check_reward_pair"]

CRITIC_LOSSES = ("wgan", "wgan_gp", "gan")


def check_reward_pair(critic_loss: str, critic_reward: str) -> None:
    """Refuse a critic loss and a :func:`~infogail_trl.transforms.critic_reward` convention
    that do not go together, with the reason.

    ``"gan"`` (``-log sigmoid(D)``) and ``"gan_logit"`` (``log(1 - D) - log D``) read the score
    as the logit of the probability that a pair is generated: only the ``"gan"`` loss (binary
    cross-entropy on logits) trains such a score. The ``"wgan"`` reward (``-D``) is valid for
    every loss: for a GAN critic ``-score`` is exactly the log-odds ``log(1 - D) - log D``, the
    same values as ``"gan_logit"``.

    Example:
        >>> from infogail_trl.objectives import check_reward_pair
        >>> check_reward_pair("gan", "wgan")  # -score of a logit: the log-odds reward
        >>> check_reward_pair("wgan", "gan")
        Traceback (most recent call last):
        ...
        ValueError: check_reward_pair: critic_reward='gan' reads the critic's score as a logit (D = sigmoid(score), the probability that a pair is generated), but critic_loss='wgan' trains an unbounded Wasserstein score, not a logit: softplus(-score) of such a score is linear on one side and zero on the other, an arbitrary reshaping of -D. Use critic_reward='wgan' (-D), or critic_loss='gan'.
    """  # noqa: E501
    if critic_loss not in CRITIC_LOSSES:
        raise ValueError(
            f"check_reward_pair: unknown critic_loss {critic_loss!r}; expected one of "
            f"{CRITIC_LOSSES}"
        )
    if critic_reward not in CONVENTIONS:
        raise ValueError(
            f"check_reward_pair: unknown critic_reward {critic_reward!r}; expected one of "
            f"{CONVENTIONS}"
        )
    if critic_loss == "gan" or critic_reward == "wgan":
        return
    why = {
        "gan": "softplus(-score) of such a score is linear on one side and zero on the other, "
        "an arbitrary reshaping of -D",
        "gan_logit": "log(1 - D) - log D of it would be the value -D under a name that claims "
        "a probability",
    }[critic_reward]
    raise ValueError(
        f"check_reward_pair: critic_reward={critic_reward!r} reads the critic's score as a logit "
        "(D = sigmoid(score), the probability that a pair is generated), but "
        f"critic_loss={critic_loss!r} trains an unbounded Wasserstein score, not a logit: {why}. "
        "Use critic_reward='wgan' (-D), or critic_loss='gan'."
    )


class CriticLoss(LossModule):
    """The critic objective of InfoGAIL (paper, Algorithm 2): D scores generated pairs *high*.

    - ``"wgan"``: minimise ``E_E[D] - E_pi[D]``; call :meth:`clip_weights` after each
      optimiser step (the paper: RMSprop, clip 0.01);
    - ``"wgan_gp"``: the same plus ``gp_coef * (||grad D(x_hat)|| - 1)^2`` on interpolates;
    - ``"gan"``: binary cross-entropy with generated = 1, expert = 0 (D is a logit).

    The reward that matches is :class:`~infogail_trl.transforms.CriticReward` (see
    :func:`check_reward_pair`).

    Input (:meth:`forward`): a tensordict with two sub-tensordicts, ``"generated"`` and
    ``"expert"`` (any batch shapes; rename them with ``set_keys(generated=..., expert=...)``),
    each holding the critic's ``in_keys``; the critic writes ``score`` (``set_keys(score=...)``,
    default: its first out_key), ``[..., 1]``. Outputs (:attr:`out_keys`): ``loss_critic`` and the
    diagnostics ``critic_generated``, ``critic_expert`` (mean scores), ``wasserstein_estimate``
    (WGAN) and ``gradient_penalty`` (WGAN-GP), detached.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_critic
        >>> from infogail_trl.objectives import CriticLoss
        >>> loss = CriticLoss(make_critic(observation_dim=10, action_dim=2), loss_type="wgan_gp")
        >>> pairs = lambda n: TensorDict(observation=torch.randn(n, 10), action=torch.randn(n, 2),
        ...                              batch_size=[n])
        >>> out = loss(TensorDict(generated=pairs(8), expert=pairs(6)))
        >>> sorted(out.keys()) == sorted(loss.out_keys)
        True
        >>> loss.in_keys[:2]
        [('generated', 'observation'), ('generated', 'action')]
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the loss; set with ``set_keys``.

        Attributes:
            generated: sub-tensordict of generated (policy) pairs.
            expert: sub-tensordict of expert pairs.
            score: the key where the critic writes D(s, a) (``[..., 1]``).
        """

        generated: NestedKey = "generated"
        expert: NestedKey = "expert"
        score: NestedKey = "critic_score"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        critic: TensorDictModuleBase,
        *,
        loss_type: str = "wgan",
        clip_value: float = 0.01,
        gp_coef: float = 10.0,
    ) -> None:
        if loss_type not in CRITIC_LOSSES:
            raise ValueError(
                f"CriticLoss: unknown loss_type {loss_type!r}; expected one of {CRITIC_LOSSES}"
            )
        if not isinstance(critic, TensorDictModuleBase):
            raise TypeError(
                f"CriticLoss: the critic must be a TensorDictModule, got {type(critic).__name__}"
            )
        super().__init__()
        self.critic = critic
        self.loss_type = loss_type
        self.clip_value = float(clip_value)
        self.gp_coef = float(gp_coef)
        if critic.out_keys and unravel_key(critic.out_keys[0]) != self.tensor_keys.score:
            self.set_keys(score=critic.out_keys[0])

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """The critic's inputs under ``generated`` and under ``expert`` (nested keys)."""
        keys = []
        for sub in (self.tensor_keys.generated, self.tensor_keys.expert):
            keys += [unravel_key((sub, k)) for k in self.critic.in_keys]
        return keys

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_critic", "critic_generated", "critic_expert"]
        if self.loss_type != "gan":
            keys.append("wasserstein_estimate")
        if self.loss_type == "wgan_gp":
            keys.append("gradient_penalty")
        return keys

    def score(self, tensordict: TensorDictBase, *, what: str = "") -> torch.Tensor:
        """D(s, a), shape ``[*batch_size, 1]`` (``what`` names the batch in error messages)."""
        score_key = self.tensor_keys.score
        return critic_score(
            self.critic, tensordict, score_key=score_key, owner="CriticLoss", what=what
        )

    def _pairs(self, tensordict: TensorDictBase, what: str) -> TensorDictBase:
        key = getattr(self.tensor_keys, what)
        sub = tensordict.get(key, None)
        if not isinstance(sub, TensorDictBase):
            raise InputKeyError(
                f"CriticLoss: expected the {what} pairs as a sub-tensordict under {key!r} "
                f"(rename with set_keys({what}=...)); the input has "
                f"{sorted(map(str, tensordict.keys()))}"
            )
        return sub

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_critic`` and diagnostics of the ``generated`` and ``expert`` sub-tensordicts."""
        generated = self._pairs(tensordict, "generated")
        expert = self._pairs(tensordict, "expert")
        d_gen = self.score(generated, what="generated")
        d_exp = self.score(expert, what="expert")
        out = TensorDict(
            critic_generated=d_gen.mean().detach(), critic_expert=d_exp.mean().detach()
        )
        if self.loss_type == "gan":
            bce = torch.nn.functional.binary_cross_entropy_with_logits
            loss = bce(d_gen, torch.ones_like(d_gen)) + bce(d_exp, torch.zeros_like(d_exp))
        else:
            loss = d_exp.mean() - d_gen.mean()
            out.set("wasserstein_estimate", -loss.detach())
            if self.loss_type == "wgan_gp":
                gp = self.gradient_penalty(generated, expert)
                out.set("gradient_penalty", gp.detach())
                loss = loss + self.gp_coef * gp
        out.set("loss_critic", loss)
        return out

    def gradient_penalty(self, generated: TensorDictBase, expert: TensorDictBase) -> torch.Tensor:
        """``E[(||grad_x D(x_hat)|| - 1)^2]`` on random interpolates of the critic's inputs.

        Both batches are flattened to pairs and the first ``min(n_generated, n_expert)`` of each
        are mixed. uint8 images are mapped to the floats the network sees (``(x - 128) / 128``,
        as :class:`~infogail_trl.modules.StateBody` does) before they are interpolated. The
        interpolation weights are drawn on the device of the inputs.
        """
        keys = list(self.critic.in_keys)
        kw = {"owner": "CriticLoss", "role": "critic"}
        g = module_inputs(self.critic, generated, keys, what="generated", **kw).reshape(-1)
        e = module_inputs(self.critic, expert, keys, what="expert", **kw).reshape(-1)
        n = min(g.shape[0], e.shape[0])
        g, e = g[:n], e[:n]
        eps = torch.rand(n, device=g.get(keys[0]).device)
        differentiable = torch.is_grad_enabled()
        # The penalty needs input gradients, also when evaluated under torch.no_grad().
        with torch.enable_grad():
            mixed, leaves = g.empty(), []
            for k in keys:
                a, b = _as_float_input(g.get(k)), _as_float_input(e.get(k))
                w = eps.reshape(n, *([1] * (a.ndim - 1)))
                x = (w * a + (1 - w) * b).detach().requires_grad_(True)
                mixed.set(k, x)
                leaves.append(x)
            score = self.score(mixed, what="interpolated")
            grads = torch.autograd.grad(score.sum(), leaves, create_graph=differentiable)
            norm = torch.cat([gr.reshape(n, -1) for gr in grads], dim=-1).norm(dim=-1)
            return (norm - 1).pow(2).mean()

    @torch.no_grad()
    def clip_weights(self) -> None:
        """Clip every critic parameter to ``[-clip_value, clip_value]`` (WGAN)."""
        for p in self.critic.parameters():
            p.clamp_(-self.clip_value, self.clip_value)


def _as_float_input(x: torch.Tensor) -> torch.Tensor:
    return scale_uint8(x) if x.dtype == torch.uint8 else x.float()

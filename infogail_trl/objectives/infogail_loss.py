"""``InfoGAILLoss``: the critic loss (WGAN + clipping, WGAN-GP, GAN) and the posterior loss."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from infogail_trl.modules.networks import scale_uint8
from infogail_trl.modules.posterior import Posterior

__all__ = ["CRITIC_LOSSES", "InfoGAILLoss"]

CRITIC_LOSSES = ("wgan", "wgan_gp", "gan")


class InfoGAILLoss(LossModule):
    """The critic and posterior objectives of InfoGAIL (paper, Algorithm 2).

    The critic D is trained to score generated pairs *high* and expert pairs *low*:
        - ``"wgan"``: minimise ``E_E[D] - E_pi[D]``; call :meth:`clip_critic_weights` after each
          optimiser step (the paper: RMSprop, clip 0.01);
        - ``"wgan_gp"``: the same plus ``gp_coef * (||grad D(x_hat)|| - 1)^2`` on interpolates;
        - ``"gan"``: binary cross-entropy with generated = 1, expert = 0 (D is a logit).
    The reward that matches is :func:`~infogail_trl.transforms.critic_reward` (``-D`` or
    ``-log D``). The posterior loss is ``-E_pi[log Q(c | s, a)]`` on generated pairs.

    The input tensordict holds two sub-tensordicts, ``"generated"`` and ``"expert"`` (rename them
    with :meth:`set_keys`). Outputs: ``loss_critic``, ``loss_posterior`` and diagnostics.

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
        posterior: Posterior,
        *,
        critic_loss: str = "wgan",
        clip_value: float = 0.01,
        gp_coef: float = 10.0,
        posterior_coef: float = 1.0,
    ) -> None:
        if critic_loss not in CRITIC_LOSSES:
            raise ValueError(
                f"InfoGAILLoss: unknown critic_loss {critic_loss!r}; "
                f"expected one of {CRITIC_LOSSES}"
            )
        if critic is posterior:
            raise ValueError("InfoGAILLoss: D and Q must be separate networks (paper, 3.3)")
        super().__init__()
        self.critic = critic
        self.posterior = posterior
        self.critic_loss_type = critic_loss
        self.clip_value = float(clip_value)
        self.gp_coef = float(gp_coef)
        self.posterior_coef = float(posterior_coef)
        self.score_key = critic.out_keys[0]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [(self.tensor_keys.expert, k) for k in self.critic.in_keys]
        keys += [(self.tensor_keys.generated, k) for k in self.critic.in_keys]
        keys += [(self.tensor_keys.generated, self.posterior.latent_key)]
        return keys

    def _inputs(self, td: TensorDictBase, keys: list[NestedKey], what: str) -> TensorDictBase:
        missing = [k for k in keys if k not in td.keys(True)]
        if missing:
            raise KeyError(
                f"InfoGAILLoss: the {what} batch lacks {missing}; it has "
                f"{sorted(map(str, td.keys(True, True)))}"
            )
        return td.select(*keys)

    def score(self, td: TensorDictBase, *, what: str = "critic") -> torch.Tensor:
        """D(s, a), shape ``[..., 1]`` (``what`` names the batch in error messages)."""
        return self.critic(self._inputs(td, list(self.critic.in_keys), what)).get(self.score_key)

    def critic_loss(self, generated: TensorDictBase, expert: TensorDictBase) -> TensorDictBase:
        """The critic objective on one generated and one expert minibatch."""
        d_gen = self.score(generated, what="generated")
        d_exp = self.score(expert, what="expert")
        out = TensorDict(
            critic_generated=d_gen.mean().detach(), critic_expert=d_exp.mean().detach()
        )
        if self.critic_loss_type == "gan":
            bce = torch.nn.functional.binary_cross_entropy_with_logits
            loss = bce(d_gen, torch.ones_like(d_gen)) + bce(d_exp, torch.zeros_like(d_exp))
        else:
            loss = d_exp.mean() - d_gen.mean()
            out.set("wasserstein_estimate", -loss.detach())
            if self.critic_loss_type == "wgan_gp":
                gp = self.gradient_penalty(generated, expert)
                out.set("gradient_penalty", gp.detach())
                loss = loss + self.gp_coef * gp
        out.set("loss_critic", loss)
        return out

    def gradient_penalty(self, generated: TensorDictBase, expert: TensorDictBase) -> torch.Tensor:
        """``E[(||grad_x D(x_hat)|| - 1)^2]`` on random interpolates of the critic's inputs.

        Both batches are flattened to pairs and the first ``min(n_generated, n_expert)`` of each
        are mixed. uint8 images are mapped to the floats the network sees (``(x - 128) / 128``,
        as :class:`~infogail_trl.modules.StateBody` does) before they are interpolated.
        """
        keys = list(self.critic.in_keys)
        g = self._inputs(generated, keys, "generated").reshape(-1)
        e = self._inputs(expert, keys, "expert").reshape(-1)
        n = min(g.shape[0], e.shape[0])
        g, e = g[:n], e[:n]
        eps = torch.rand(n, device=g.device)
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
            score = self.critic(mixed).get(self.score_key)
            grads = torch.autograd.grad(score.sum(), leaves, create_graph=differentiable)
            norm = torch.cat([gr.reshape(n, -1) for gr in grads], dim=-1).norm(dim=-1)
            return (norm - 1).pow(2).mean()

    @torch.no_grad()
    def clip_critic_weights(self) -> None:
        """Clip every critic parameter to ``[-clip_value, clip_value]`` (WGAN)."""
        for p in self.critic.parameters():
            p.clamp_(-self.clip_value, self.clip_value)

    def posterior_loss(self, generated: TensorDictBase) -> TensorDictBase:
        """``-E[log Q(c | s, a)]`` on generated pairs (their code is known)."""
        keys = [*self.posterior.in_keys, self.posterior.latent_key]
        td = self._inputs(generated, keys, "generated")
        c = td.get(self.posterior.latent_key)
        log_q = self.posterior.log_prob_from_outputs(self.posterior(td), c)
        out = TensorDict(loss_posterior=-self.posterior_coef * log_q.mean())
        if self.posterior.discrete:
            hit = td.get("posterior_logits").argmax(-1) == c.argmax(-1)
            out.set("posterior_accuracy", hit.float().mean())
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_critic``, ``loss_posterior`` and diagnostics of a generated + expert batch."""
        batches = []
        for what, key in (
            ("generated", self.tensor_keys.generated),
            ("expert", self.tensor_keys.expert),
        ):
            sub = tensordict.get(key, None)
            if not isinstance(sub, TensorDictBase):
                raise KeyError(
                    f"InfoGAILLoss: expected the {what} pairs as a sub-tensordict under {key!r} "
                    f"(rename with set_keys({what}=...)); the input has "
                    f"{sorted(map(str, tensordict.keys()))}"
                )
            batches.append(sub)
        generated, expert = batches
        out = self.critic_loss(generated, expert)
        out.update(self.posterior_loss(generated))
        return out


def _as_float_input(x: torch.Tensor) -> torch.Tensor:
    return scale_uint8(x) if x.dtype == torch.uint8 else x.float()

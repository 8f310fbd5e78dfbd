"""The posterior Q(c | s, a): softmax over discrete codes, factored Gaussian for continuous ones."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from infogail_trl.modules.networks import StateBody, state_body

__all__ = ["Posterior", "make_posterior"]


class Posterior(TensorDictModuleBase):
    """Q(c | s, a), separate from the critic (paper, section 3.3).

    Discrete codes: writes ``posterior_logits`` ``[..., K]``. Continuous codes: writes
    ``posterior_loc`` and ``posterior_scale``. :meth:`log_prob` scores the code in ``latent_key``;
    :meth:`predict` gives the most likely code index (discrete).
    """

    def __init__(
        self,
        body: StateBody,
        *,
        in_keys: Sequence[NestedKey],
        latent_dim: int,
        discrete: bool,
        latent_key: NestedKey = "latent",
    ) -> None:
        super().__init__()
        self.body = body
        self.in_keys = list(in_keys)
        self.latent_dim = int(latent_dim)
        self.discrete = bool(discrete)
        self.latent_key = latent_key
        self.out_keys = ["posterior_logits"] if discrete else ["posterior_loc", "posterior_scale"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if k not in tensordict.keys(True)]
        if missing:
            raise KeyError(f"Posterior: missing input keys {missing}")
        out = self.body(*(tensordict.get(k) for k in self.in_keys))
        if self.discrete:
            tensordict.set("posterior_logits", out)
        else:
            loc, log_scale = out.chunk(2, dim=-1)
            tensordict.set("posterior_loc", loc)
            tensordict.set("posterior_scale", log_scale.clamp(-5.0, 2.0).exp())
        return tensordict

    def log_prob(
        self, tensordict: TensorDictBase, latent: torch.Tensor | None = None
    ) -> torch.Tensor:
        """log Q(c | s, a), shape ``[...]``; ``c`` from ``latent`` or the tensordict."""
        c = tensordict.get(self.latent_key) if latent is None else latent
        return self.log_prob_from_outputs(self(tensordict.select(*self.in_keys)), c)

    def log_prob_from_outputs(self, outputs: TensorDictBase, c: torch.Tensor) -> torch.Tensor:
        """log Q(c | s, a) from the outputs this module already wrote into ``outputs``."""
        if c.shape[-1] != self.latent_dim:
            raise ValueError(
                f"Posterior.log_prob: {self.latent_key!r} must end in dim {self.latent_dim}, "
                f"got {tuple(c.shape)}"
            )
        if self.discrete:
            # For a one-hot c this is log softmax(logits)[c]; a soft code gives the cross-entropy.
            return (c * outputs.get("posterior_logits").log_softmax(-1)).sum(-1)
        loc, scale = outputs.get("posterior_loc"), outputs.get("posterior_scale")
        z = (c - loc) / scale
        return (-0.5 * z.pow(2) - scale.log() - 0.5 * math.log(2 * math.pi)).sum(-1)

    @torch.no_grad()
    def predict(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The most likely code index under Q (discrete codes), shape ``[...]``."""
        if not self.discrete:
            raise ValueError("Posterior.predict: only defined for discrete codes")
        return self(tensordict.select(*self.in_keys)).get("posterior_logits").argmax(-1)


def make_posterior(
    *,
    observation_dim: int | None = None,
    observation_shape: Sequence[int] | None = None,
    action_dim: int,
    latent_dim: int,
    discrete: bool = True,
    aux_dim: int = 0,
    observation_key: NestedKey = "observation",
    aux_key: NestedKey = "aux",
    action_key: NestedKey = "action",
    latent_key: NestedKey = "latent",
    hidden: Sequence[int] = (128, 128),
    activation: str = "tanh",
    conv_channels: Sequence[int] = (32, 64, 128),
    conv_strides: Sequence[int] = (2, 2, 2),
) -> Posterior:
    """Build Q(c | s, a).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_posterior
        >>> q = make_posterior(observation_dim=10, action_dim=2, latent_dim=3)
        >>> td = TensorDict(observation=torch.zeros(4, 10), action=torch.zeros(4, 2),
        ...                 latent=torch.eye(3)[[0, 1, 2, 0]], batch_size=[4])
        >>> q.log_prob(td).shape
        torch.Size([4])
    """
    body, in_keys = state_body(
        observation_dim=observation_dim,
        observation_shape=observation_shape,
        aux_dim=aux_dim,
        observation_key=observation_key,
        aux_key=aux_key,
        input_key=action_key,
        input_dim=action_dim,
        out_dim=latent_dim if discrete else 2 * latent_dim,
        hidden=hidden,
        activation=activation,
        conv_channels=conv_channels,
        conv_strides=conv_strides,
    )
    return Posterior(
        body, in_keys=in_keys, latent_dim=latent_dim, discrete=discrete, latent_key=latent_key
    )

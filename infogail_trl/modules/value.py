"""The value function V(s, c), the baseline of the policy step."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.modules import ValueOperator

from infogail_trl.modules.networks import state_body

__all__ = ["make_value"]


def make_value(
    *,
    observation_dim: int | None = None,
    observation_shape: Sequence[int] | None = None,
    latent_dim: int,
    aux_dim: int = 0,
    observation_key: NestedKey = "observation",
    aux_key: NestedKey = "aux",
    latent_key: NestedKey = "latent",
    hidden: Sequence[int] = (128, 128),
    activation: str = "tanh",
    conv_channels: Sequence[int] = (256, 256),
    conv_strides: Sequence[int] = (1, 2),
    layout: str = "concat",
) -> TensorDictModule:
    """Build V(s, c) as a torchrl ``ValueOperator`` writing ``state_value``.

    ``layout``: ``"concat"`` (the code concatenated, as the authors' baseline) or ``"additive"``
    (the code added in through its own dense layer, as the authors' policy); see
    :func:`~infogail_trl.modules.make_policy`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_value
        >>> v = make_value(observation_dim=10, latent_dim=3)
        >>> v(TensorDict(observation=torch.zeros(4, 10), latent=torch.zeros(4, 3),
        ...              batch_size=[4]))["state_value"].shape
        torch.Size([4, 1])
    """
    body, in_keys = state_body(
        observation_dim=observation_dim,
        observation_shape=observation_shape,
        aux_dim=aux_dim,
        observation_key=observation_key,
        aux_key=aux_key,
        input_key=latent_key,
        input_dim=latent_dim,
        out_dim=1,
        hidden=hidden,
        activation=activation,
        conv_channels=conv_channels,
        conv_strides=conv_strides,
        layout=layout,
    )
    return ValueOperator(body, in_keys=in_keys)

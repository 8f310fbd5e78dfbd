"""The critic (discriminator) D(s, a): one score per step, no code input (paper, section 3.3)."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

from infogail_trl.modules.networks import state_body

__all__ = ["make_critic"]


def make_critic(
    *,
    observation_dim: int | None = None,
    observation_shape: Sequence[int] | None = None,
    action_dim: int,
    aux_dim: int = 0,
    observation_key: NestedKey = "observation",
    aux_key: NestedKey = "aux",
    action_key: NestedKey = "action",
    out_key: NestedKey = "critic_score",
    hidden: Sequence[int] = (128, 128),
    activation: str = "tanh",
    conv_channels: Sequence[int] = (32, 64, 128),
    conv_strides: Sequence[int] = (2, 2, 2),
) -> TensorDictModule:
    """Build D(s, a) writing ``critic_score`` (``[..., 1]``); high means "looks generated".

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_critic
        >>> d = make_critic(observation_dim=10, action_dim=2)
        >>> d(TensorDict(observation=torch.zeros(4, 10), action=torch.zeros(4, 2),
        ...              batch_size=[4]))["critic_score"].shape
        torch.Size([4, 1])
    """
    body, in_keys = state_body(
        observation_dim=observation_dim,
        observation_shape=observation_shape,
        aux_dim=aux_dim,
        observation_key=observation_key,
        aux_key=aux_key,
        input_key=action_key,
        input_dim=action_dim,
        out_dim=1,
        hidden=hidden,
        activation=activation,
        conv_channels=conv_channels,
        conv_strides=conv_strides,
    )
    return TensorDictModule(body, in_keys=in_keys, out_keys=[out_key])

"""The critic (discriminator) D(s, a): one score per step, no code input (paper, section 3.3)."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

from infogail_trl.modules.networks import StandardizedVectors, state_body

__all__ = ["fit_critic_inputs", "make_critic"]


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
    standardize_vectors: bool = False,
) -> TensorDictModule:
    """Build D(s, a) writing ``critic_score`` (``[..., 1]``); high means "looks generated".

    ``standardize_vectors``: D standardizes its aux and action inputs
    (:class:`~infogail_trl.modules.networks.StandardizedVectors`), with the statistics that
    :func:`fit_critic_inputs` sets from the expert's pairs.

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
        standardize_vectors=standardize_vectors,
    )
    return TensorDictModule(body, in_keys=in_keys, out_keys=[out_key])


def fit_critic_inputs(critic: TensorDictModule, expert: TensorDictBase) -> bool:
    """Fit a standardizing critic's statistics to ``expert``'s vector inputs (aux, action).

    Returns whether there was anything to fit (``False`` for a critic built without
    ``standardize_vectors``; it is left unchanged).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> d = make_critic(observation_dim=3, action_dim=2, standardize_vectors=True)
        >>> fit_critic_inputs(d, TensorDict(observation=torch.zeros(50, 3),
        ...                                 action=torch.randn(50, 2) * 3 + 1, batch_size=[50]))
        True
        >>> d.module.loc.shape
        torch.Size([2])
    """
    body = critic.module
    if not isinstance(body, StandardizedVectors):
        return False
    keys = critic.in_keys[1:]
    missing = [k for k in keys if k not in expert.keys(include_nested=True)]
    if missing:
        raise KeyError(
            f"fit_critic_inputs: the expert data lacks the critic's inputs {missing} "
            f"(has {sorted(map(str, expert.keys()))})"
        )
    body.fit(*(expert.get(k) for k in keys))
    return True

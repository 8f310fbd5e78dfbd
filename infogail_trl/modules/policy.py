"""The policy pi(a | s, c): a Gaussian with fixed or learned std, optionally tanh-bounded."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import IndependentNormal, TanhNormal

from infogail_trl.modules.networks import AuxSubset, Body, state_body

__all__ = ["GaussianPolicyNet", "init_head_", "make_policy"]


class GaussianPolicyNet(nn.Module):
    """``(state, [aux], code) -> (loc, scale)`` with a state-independent std.

    ``body`` is any :class:`~infogail_trl.modules.networks.Body` (``StateBody``,
    ``AdditiveCodeBody``) whose output size is the action's.

    ``learn_std=False`` keeps the std fixed at ``exp(log_std)`` (the paper: H(pi) is constant).
    """

    def __init__(
        self,
        body: Body | AuxSubset,
        *,
        action_dim: int,
        log_std: float | Sequence[float],
        learn_std: bool,
    ) -> None:
        super().__init__()
        self.body = body
        log_std = torch.as_tensor(log_std, dtype=torch.float32)
        if log_std.numel() not in (1, action_dim) or log_std.ndim > 1:
            raise ValueError(
                f"GaussianPolicyNet: log_std must be one number or one per action "
                f"({action_dim}), got {log_std.tolist()}"
            )
        log_std = log_std.reshape(-1).expand(action_dim).clone()
        if learn_std:
            self.log_std = nn.Parameter(log_std)
        else:
            self.register_buffer("log_std", log_std)

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.body(*inputs)
        return loc, self.log_std.exp().expand_as(loc)


def init_head_(body: Body | AuxSubset, *, std: float) -> Body | AuxSubset:
    """Draws the output layer's weights of ``body`` from ``N(0, std^2)``, zeroes its biases.

    Example:
        >>> from infogail_trl.modules.networks import StateBody
        >>> body = init_head_(StateBody(state_shape=(4,), out_dim=2), std=0.0)
        >>> int(body.head.weight.count_nonzero()), int(body.head.bias.count_nonzero())
        (0, 0)
    """
    head = getattr(body, "head", None)
    if not isinstance(head, nn.Linear):
        raise TypeError(
            f"init_head_: {type(body).__name__} has no linear output layer `head` to initialise"
        )
    if std < 0:
        raise ValueError(f"init_head_: std must be >= 0, got {std}")
    with torch.no_grad():
        nn.init.normal_(head.weight, std=float(std))
        nn.init.zeros_(head.bias)
    return body


def make_policy(
    *,
    observation_dim: int | None = None,
    observation_shape: Sequence[int] | None = None,
    action_dim: int,
    latent_dim: int,
    aux_dim: int = 0,
    observation_key: NestedKey = "observation",
    aux_key: NestedKey = "aux",
    latent_key: NestedKey = "latent",
    hidden: Sequence[int] = (128, 128),
    activation: str = "tanh",
    log_std: float | Sequence[float] = -1.0,
    learn_std: bool = False,
    bounded: bool = False,
    low: float = -1.0,
    high: float = 1.0,
    conv_channels: Sequence[int] = (256, 256),
    conv_strides: Sequence[int] = (1, 2),
    layout: str = "concat",
    head_init_std: float | None = None,
    aux_index: Sequence[int] | None = None,
) -> ProbabilisticActor:
    """Build pi(a | s, c) as a torchrl ``ProbabilisticActor`` writing loc, scale, action, log-prob.

    Vector states: ``observation_dim``; image or feature-map states: ``observation_shape``
    ``(C, H, W)`` with an optional ``aux_dim`` vector (the authors' conv 256-256 layout).
    ``bounded=True`` squashes actions into ``[low, high]`` with a TanhNormal. ``log_std``: one
    number, or one per action. ``layout``: ``"concat"`` (the code concatenated with the state's
    features, :class:`~infogail_trl.modules.networks.StateBody`) or ``"additive"`` (the authors'
    policy: the code through its own dense layer added to the last hidden layer,
    :class:`~infogail_trl.modules.networks.AdditiveCodeBody`). ``head_init_std``: draw the output
    layer's weights from ``N(0, head_init_std^2)`` with zero biases (the authors: ``1e-4``, so
    the first actions are the squashed zero); ``None`` keeps torch's default initialisation.
    ``aux_index``: the aux entries the policy reads (``None``: all;
    :class:`~infogail_trl.modules.networks.AuxSubset`).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_policy
        >>> pi = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
        >>> td = pi(TensorDict(observation=torch.zeros(5, 10), latent=torch.eye(3)[[0] * 5],
        ...                    batch_size=[5]))
        >>> td["action"].shape, td["action_log_prob"].shape
        (torch.Size([5, 2]), torch.Size([5]))
    """
    body, in_keys = state_body(
        observation_dim=observation_dim,
        observation_shape=observation_shape,
        aux_dim=aux_dim,
        observation_key=observation_key,
        aux_key=aux_key,
        input_key=latent_key,
        input_dim=latent_dim,
        out_dim=action_dim,
        hidden=hidden,
        activation=activation,
        conv_channels=conv_channels,
        conv_strides=conv_strides,
        layout=layout,
        aux_index=aux_index,
    )
    if head_init_std is not None:
        init_head_(body, std=head_init_std)
    net = TensorDictModule(
        GaussianPolicyNet(body, action_dim=action_dim, log_std=log_std, learn_std=learn_std),
        in_keys=in_keys,
        out_keys=["loc", "scale"],
    )
    if bounded:
        dist_class, dist_kwargs = TanhNormal, {"low": low, "high": high, "upscale": 1.0}
    else:
        dist_class, dist_kwargs = IndependentNormal, {"upscale": 1.0}
    return ProbabilisticActor(
        net,
        in_keys=["loc", "scale"],
        distribution_class=dist_class,
        distribution_kwargs=dist_kwargs,
        return_log_prob=True,
    )

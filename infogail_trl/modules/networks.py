"""Network bodies shared by the policy, critic, posterior and value builders.

A body reads a state (a vector, or an image / feature map with an optional aux vector, the
paper's layout) plus extra vectors (the code c, the action a), and maps them to an output.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey
from torch import nn

__all__ = ["ACTIVATIONS", "StateBody", "activation_class", "scale_uint8"]

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "leaky_relu": nn.LeakyReLU, "elu": nn.ELU}


def activation_class(name: str) -> type[nn.Module]:
    """The activation module named ``name`` (one of :data:`ACTIVATIONS`)."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(
            f"unknown activation {name!r}; expected one of {sorted(ACTIVATIONS)}"
        ) from None


def scale_uint8(image: torch.Tensor) -> torch.Tensor:
    """uint8 pixels to the floats the networks see: ``(x - 128) / 128`` (the authors' scaling).

    Example:
        >>> import torch
        >>> from infogail_trl.modules.networks import scale_uint8
        >>> scale_uint8(torch.tensor([0, 128, 255], dtype=torch.uint8)).tolist()
        [-1.0, 0.0, 0.9921875]
    """
    return (image.float() - 128.0) / 128.0


class StateBody(nn.Module):
    """``f(state, *vectors)``: an optional conv trunk for image states, then an MLP.

    Args:
        state_shape: ``(d,)`` for a vector state; ``(C, H, W)`` for an image or feature map.
        extra_dims: sizes of the vectors concatenated after the trunk (aux, code, action).
        out_dim: output size.
        hidden: MLP widths.
        conv_channels, conv_strides, kernel_size: the conv trunk (image states only).
        activation: name in :data:`ACTIVATIONS`.

    uint8 images are scaled to ``(x - 128) / 128`` (the authors' convention).

    Example:
        >>> import torch
        >>> from infogail_trl.modules.networks import StateBody
        >>> body = StateBody(state_shape=(3, 50, 50), extra_dims=(10, 3), out_dim=1)
        >>> body(torch.zeros(4, 3, 50, 50, dtype=torch.uint8), torch.zeros(4, 10),
        ...      torch.zeros(4, 3)).shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        *,
        state_shape: Sequence[int],
        extra_dims: Sequence[int] = (),
        out_dim: int,
        hidden: Sequence[int] = (128, 128),
        conv_channels: Sequence[int] = (32, 64, 128),
        conv_strides: Sequence[int] = (2, 2, 2),
        kernel_size: int = 3,
        activation: str = "tanh",
    ) -> None:
        super().__init__()
        state_shape = tuple(int(s) for s in state_shape)
        if len(state_shape) not in (1, 3):
            raise ValueError(f"StateBody: state_shape must be (d,) or (C, H, W), got {state_shape}")
        if len(conv_channels) != len(conv_strides):
            raise ValueError("StateBody: conv_channels and conv_strides must have the same length")
        act = activation_class(activation)
        self.state_shape = state_shape
        self.extra_dims = tuple(int(d) for d in extra_dims)
        if len(state_shape) == 3:
            layers: list[nn.Module] = []
            channels = state_shape[0]
            for c, s in zip(conv_channels, conv_strides, strict=True):
                layers += [nn.Conv2d(channels, c, kernel_size, stride=s), act()]
                channels = c
            layers.append(nn.Flatten())
            self.trunk = nn.Sequential(*layers)
            with torch.no_grad():
                trunk_dim = self.trunk(torch.zeros(1, *state_shape)).shape[-1]
        else:
            self.trunk = nn.Identity()
            trunk_dim = state_shape[0]
        widths = [trunk_dim + sum(self.extra_dims), *hidden]
        mlp: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:], strict=True):
            mlp += [nn.Linear(a, b), act()]
        mlp.append(nn.Linear(widths[-1], out_dim))
        self.mlp = nn.Sequential(*mlp)
        self.out_dim = int(out_dim)

    def forward(self, state: torch.Tensor, *vectors: torch.Tensor) -> torch.Tensor:
        nd = len(self.state_shape)
        if tuple(state.shape[-nd:]) != self.state_shape:
            raise ValueError(
                f"StateBody: expected a state of shape [..., "
                f"{', '.join(map(str, self.state_shape))}], got {tuple(state.shape)}"
            )
        if len(vectors) != len(self.extra_dims):
            raise ValueError(
                f"StateBody: expected {len(self.extra_dims)} extra inputs, got {len(vectors)}"
            )
        for i, (v, d) in enumerate(zip(vectors, self.extra_dims, strict=True)):
            if v.shape[-1] != d:
                raise ValueError(
                    f"StateBody: extra input {i} must end in dim {d}, got {tuple(v.shape)}"
                )
        lead = state.shape[:-nd]
        if state.dtype == torch.uint8:
            state = scale_uint8(state)
        h = self.trunk(state.reshape(-1, *self.state_shape).float())
        h = torch.cat([h, *(v.reshape(-1, v.shape[-1]).to(h.dtype) for v in vectors)], dim=-1)
        return self.mlp(h).reshape(*lead, self.out_dim)


def state_body(
    *,
    observation_dim: int | None,
    observation_shape: Sequence[int] | None,
    aux_dim: int,
    observation_key: NestedKey,
    aux_key: NestedKey,
    input_key: NestedKey,
    input_dim: int,
    out_dim: int,
    **body_kwargs,
) -> tuple[StateBody, list[NestedKey]]:
    """The body of ``f(s, [aux], x)`` and its in_keys, shared by the four network builders.

    ``s`` is a vector (``observation_dim``) or an image / feature map (``observation_shape``);
    ``x`` is the code (policy, value) or the action (critic, posterior).
    """
    if (observation_dim is None) == (observation_shape is None):
        raise ValueError("give exactly one of observation_dim (vector) or observation_shape")
    state_shape = (
        (int(observation_dim),)
        if observation_dim is not None
        else tuple(int(s) for s in observation_shape)
    )
    body = StateBody(
        state_shape=state_shape,
        extra_dims=([aux_dim] if aux_dim else []) + [input_dim],
        out_dim=out_dim,
        **body_kwargs,
    )
    in_keys = [observation_key] + ([aux_key] if aux_dim else []) + [input_key]
    return body, in_keys

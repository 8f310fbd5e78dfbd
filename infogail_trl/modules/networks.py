"""Network bodies shared by the policy, critic, posterior and value builders.

A body reads a state (a vector, or an image / feature map with an optional aux vector, the
paper's layout) plus extra vectors (the code c, the action a), and maps them to an output. Two
layouts (:data:`LAYOUTS`):

- ``"concat"`` (:class:`StateBody`): every extra vector is concatenated after the conv trunk;
- ``"additive"`` (:class:`AdditiveCodeBody`): the authors' policy, where the last extra vector
  (the code) goes through a dense layer of its own whose output is *added* to the last hidden
  layer's pre-activation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial

import torch
from tensordict.utils import NestedKey
from torch import nn

__all__ = [
    "ACTIVATIONS",
    "LAYOUTS",
    "AdditiveCodeBody",
    "AuxSubset",
    "InputSubset",
    "Body",
    "StandardizedVectors",
    "StateBody",
    "activation_class",
    "body_class",
    "conv_trunk",
    "scale_uint8",
]

ACTIVATIONS = {
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    # torch's default negative slope, 0.01
    "leaky_relu": nn.LeakyReLU,
    # Keras' default negative slope, 0.3: the authors' LeakyReLU() (Keras 1.2)
    "leaky_relu_0.3": partial(nn.LeakyReLU, 0.3),
    "elu": nn.ELU,
}


def activation_class(name: str) -> Callable[[], nn.Module]:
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


def conv_trunk(
    state_shape: Sequence[int],
    *,
    conv_channels: Sequence[int] = (32, 64, 128),
    conv_strides: Sequence[int] = (2, 2, 2),
    kernel_size: int = 3,
    activation: str = "tanh",
) -> tuple[nn.Module, int]:
    """The trunk of a state and the size of its flat output.

    ``(C, H, W)`` states: unpadded ``kernel_size`` convolutions, each followed by the activation,
    then a flatten; ``(d,)`` states: ``nn.Identity`` (size ``d``).

    Example:
        >>> from infogail_trl.modules.networks import conv_trunk
        >>> conv_trunk((1024, 7, 13), conv_channels=(256, 256), conv_strides=(1, 2))[1]
        2560
        >>> conv_trunk((10,))
        (Identity(), 10)
    """
    state_shape = tuple(int(s) for s in state_shape)
    if len(state_shape) not in (1, 3):
        raise ValueError(f"conv_trunk: state_shape must be (d,) or (C, H, W), got {state_shape}")
    if len(conv_channels) != len(conv_strides):
        raise ValueError(
            f"conv_trunk: conv_channels {tuple(conv_channels)} and conv_strides "
            f"{tuple(conv_strides)} must have the same length"
        )
    if len(state_shape) == 1:
        return nn.Identity(), state_shape[0]
    act = activation_class(activation)
    layers: list[nn.Module] = []
    channels, (height, width) = state_shape[0], state_shape[1:]
    for c, s in zip(conv_channels, conv_strides, strict=True):
        layers += [nn.Conv2d(channels, int(c), kernel_size, stride=int(s)), act()]
        channels = int(c)
        height, width = (height - kernel_size) // s + 1, (width - kernel_size) // s + 1
        if height < 1 or width < 1:
            raise ValueError(
                f"conv_trunk: a state of shape {state_shape} is too small for the convolutions "
                f"(channels {tuple(conv_channels)}, strides {tuple(conv_strides)}, kernel "
                f"{kernel_size})"
            )
    layers.append(nn.Flatten())
    return nn.Sequential(*layers), channels * height * width


def _mlp(widths: Sequence[int], act: type[nn.Module]) -> list[nn.Module]:
    """``Linear, act`` for each consecutive pair of ``widths``."""
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Linear(a, b), act()]
    return layers


class Body(nn.Module):
    """The input side shared by the bodies: shape checks, uint8 scaling, the conv trunk.

    Subclasses call :meth:`_setup` first (it builds ``self.trunk``, :func:`conv_trunk`), then
    their own layers, and implement ``forward(state, *vectors)`` with :meth:`encode`.
    """

    state_shape: tuple[int, ...]
    extra_dims: tuple[int, ...]
    out_dim: int
    trunk: nn.Module

    def _setup(
        self,
        state_shape: Sequence[int],
        extra_dims: Sequence[int],
        out_dim: int,
        *,
        conv_channels: Sequence[int],
        conv_strides: Sequence[int],
        kernel_size: int,
        activation: str,
    ) -> tuple[int, Callable[[], nn.Module]]:
        """Check and store the shapes, build ``self.trunk``; returns ``(trunk output size,
        activation class)`` for the subclass's layers."""
        state_shape = tuple(int(s) for s in state_shape)
        name = type(self).__name__
        if len(state_shape) not in (1, 3):
            raise ValueError(f"{name}: state_shape must be (d,) or (C, H, W), got {state_shape}")
        self.state_shape = state_shape
        self.extra_dims = tuple(int(d) for d in extra_dims)
        self.out_dim = int(out_dim)
        act = activation_class(activation)
        self.trunk, trunk_dim = conv_trunk(
            self.state_shape,
            conv_channels=conv_channels,
            conv_strides=conv_strides,
            kernel_size=kernel_size,
            activation=activation,
        )
        return trunk_dim, act

    def encode(
        self, state: torch.Tensor, vectors: Sequence[torch.Tensor]
    ) -> tuple[torch.Size, torch.Tensor, list[torch.Tensor]]:
        """``(leading dims, trunk(state) [n, t], vectors as [n, d])`` after checking shapes."""
        name = type(self).__name__
        nd = len(self.state_shape)
        if tuple(state.shape[-nd:]) != self.state_shape:
            raise ValueError(
                f"{name}: expected a state of shape [..., "
                f"{', '.join(map(str, self.state_shape))}], got {tuple(state.shape)}"
            )
        if len(vectors) != len(self.extra_dims):
            raise ValueError(
                f"{name}: expected {len(self.extra_dims)} extra inputs, got {len(vectors)}"
            )
        for i, (v, d) in enumerate(zip(vectors, self.extra_dims, strict=True)):
            if v.shape[-1] != d:
                raise ValueError(
                    f"{name}: extra input {i} must end in dim {d}, got {tuple(v.shape)}"
                )
        lead = state.shape[:-nd]
        if state.dtype == torch.uint8:
            state = scale_uint8(state)
        h = self.trunk(state.reshape(-1, *self.state_shape).float())
        return lead, h, [v.reshape(-1, v.shape[-1]).to(h.dtype) for v in vectors]


class StateBody(Body):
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
        trunk_dim, act = self._setup(
            state_shape,
            extra_dims,
            out_dim,
            conv_channels=conv_channels,
            conv_strides=conv_strides,
            kernel_size=kernel_size,
            activation=activation,
        )
        widths = [trunk_dim + sum(self.extra_dims), *hidden]
        self.mlp = nn.Sequential(*_mlp(widths, act), nn.Linear(widths[-1], self.out_dim))

    @property
    def head(self) -> nn.Linear:
        """The output layer."""
        return self.mlp[-1]

    def forward(self, state: torch.Tensor, *vectors: torch.Tensor) -> torch.Tensor:
        lead, h, vectors = self.encode(state, vectors)
        return self.mlp(torch.cat([h, *vectors], dim=-1)).reshape(*lead, self.out_dim)


class AdditiveCodeBody(Body):
    """``f(state, *vectors, code)``: the authors' policy layout, the code *added* in.

    The conv trunk's output is concatenated with the vectors before the code (e.g. aux) and
    goes through the dense layers ``hidden``; the last of them has no activation of its own:
    the code goes through its own dense layer of the same width, the two are summed, then the
    activation and the output layer follow. In the authors' code (``create_generator``): conv
    256 3x3, conv 256 3x3 stride 2, flatten, concat aux, dense 256, dense 128, + dense 128 of
    the code, LeakyReLU, action heads.

    Args:
        state_shape: ``(d,)`` for a vector state; ``(C, H, W)`` for an image or feature map.
        extra_dims: sizes of the extra vectors; the **last** one is the code (added), the others
            are concatenated after the trunk.
        out_dim: output size.
        hidden: dense widths (at least one); the code is added to the last.
        conv_channels, conv_strides, kernel_size: the conv trunk (image states only).
        activation: name in :data:`ACTIVATIONS`.

    Example:
        >>> import torch
        >>> from infogail_trl.modules.networks import AdditiveCodeBody
        >>> body = AdditiveCodeBody(state_shape=(64, 7, 13), extra_dims=(6, 2), out_dim=2,
        ...                         conv_channels=(8, 8), conv_strides=(1, 2))
        >>> body(torch.zeros(4, 64, 7, 13), torch.zeros(4, 6), torch.eye(2)[[0, 1, 0, 1]]).shape
        torch.Size([4, 2])
    """

    def __init__(
        self,
        *,
        state_shape: Sequence[int],
        extra_dims: Sequence[int],
        out_dim: int,
        hidden: Sequence[int] = (256, 128),
        conv_channels: Sequence[int] = (256, 256),
        conv_strides: Sequence[int] = (1, 2),
        kernel_size: int = 3,
        activation: str = "leaky_relu",
    ) -> None:
        super().__init__()
        if not extra_dims:
            raise ValueError(
                "AdditiveCodeBody: needs at least one extra input (the code, added in last)"
            )
        if len(hidden) < 1:
            raise ValueError("AdditiveCodeBody: hidden needs at least one width (the code's)")
        trunk_dim, act = self._setup(
            state_shape,
            extra_dims,
            out_dim,
            conv_channels=conv_channels,
            conv_strides=conv_strides,
            kernel_size=kernel_size,
            activation=activation,
        )
        widths = [trunk_dim + sum(self.extra_dims[:-1]), *(int(w) for w in hidden)]
        # the last dense layer is linear: the code's dense layer is added before its activation
        self.mlp = nn.Sequential(*_mlp(widths[:-1], act), nn.Linear(widths[-2], widths[-1]))
        self.code = nn.Linear(self.extra_dims[-1], widths[-1])
        self.activation = act()
        self.head = nn.Linear(widths[-1], self.out_dim)

    def forward(self, state: torch.Tensor, *vectors: torch.Tensor) -> torch.Tensor:
        lead, h, vectors = self.encode(state, vectors)
        *concatenated, code = vectors
        h = self.mlp(torch.cat([h, *concatenated], dim=-1)) + self.code(code)
        return self.head(self.activation(h)).reshape(*lead, self.out_dim)


#: The body layouts by name: ``"concat"`` (everything concatenated) and ``"additive"`` (the
#: authors' policy: the code added in through its own dense layer).
LAYOUTS: dict[str, type[Body]] = {"concat": StateBody, "additive": AdditiveCodeBody}


def body_class(layout: str) -> type[Body]:
    """The body class of ``layout`` (one of :data:`LAYOUTS`).

    Example:
        >>> from infogail_trl.modules.networks import body_class
        >>> body_class("additive").__name__
        'AdditiveCodeBody'
    """
    try:
        return LAYOUTS[layout]
    except KeyError:
        raise ValueError(f"unknown layout {layout!r}; expected one of {sorted(LAYOUTS)}") from None


class InputSubset(nn.Module):
    """A body that reads only some entries of its vector inputs (those after the state).

    ``f(state, v_0, v_1, ...) = body(state, v_0[..., index[0]], v_1[..., index[1]], ...)``;
    ``index[i]`` None reads ``v_i`` whole, and vectors past ``len(index)`` pass whole. ``body``
    is built for the selected sizes; ``names`` name the vectors in errors. E.g. a posterior Q
    that must not see the speed and the acceleration, so that the codes cannot be told apart by
    them (README, turn).

    Example:
        >>> import torch
        >>> from infogail_trl.modules.networks import InputSubset, StateBody
        >>> body = InputSubset(StateBody(state_shape=(4,), extra_dims=(2, 1), out_dim=1),
        ...                    index=[[0, 5], [1]], dims=[6, 2])
        >>> body(torch.zeros(7, 4), torch.zeros(7, 6), torch.zeros(7, 2)).shape
        torch.Size([7, 1])
    """

    def __init__(
        self,
        body: nn.Module,
        *,
        index: Sequence[Sequence[int] | None],
        dims: Sequence[int],
        names: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        self.names = (
            tuple(names) if names is not None else tuple(f"input {i}" for i in range(len(dims)))
        )
        if len(index) != len(dims) or not index or len(self.names) != len(dims):
            raise ValueError(
                f"{type(self).__name__}: one index (or None) and one name per vector size, got "
                f"{len(index)} indices and names {list(self.names)} for sizes {list(dims)}"
            )
        self.body = body
        self.dims = tuple(int(d) for d in dims)
        self._selected: list[int] = []
        for i, (ix, dim) in enumerate(zip(index, self.dims, strict=True)):
            if ix is None:
                continue
            ix = [int(j) for j in ix]
            if not ix or len(set(ix)) != len(ix) or not all(0 <= j < dim for j in ix):
                raise ValueError(
                    f"{type(self).__name__}: index must be distinct entries of the {dim}-dim "
                    f"{self.names[i]} (0..{dim - 1}), got {ix}"
                )
            self.register_buffer(f"index_{i}", torch.tensor(ix, dtype=torch.long), persistent=False)
            self._selected.append(i)

    @property
    def head(self) -> nn.Module:
        """The wrapped body's output layer."""
        return self.body.head

    def forward(self, state: torch.Tensor, *vectors: torch.Tensor) -> torch.Tensor:
        vectors = list(vectors)
        if len(vectors) < len(self.dims):
            raise ValueError(
                f"{type(self).__name__}: expected at least {len(self.dims)} vector inputs, got "
                f"{len(vectors)}"
            )
        for i in self._selected:
            if vectors[i].shape[-1] != self.dims[i]:
                raise ValueError(
                    f"{type(self).__name__}: {self.names[i]} must end in dim "
                    f"{self.dims[i]}, got {tuple(vectors[i].shape)}"
                )
            vectors[i] = vectors[i].index_select(-1, getattr(self, f"index_{i}"))
        return self.body(state, *vectors)


class AuxSubset(InputSubset):
    """A body that reads only the entries ``index`` of its aux input (its second input).

    ``f(state, aux, x) = body(state, aux[..., index], x)``; ``body`` is built for
    ``len(index)`` aux entries. E.g. a driving policy that must not see its previous actions
    (the "copycat" failure of imitation from observation histories) while D and Q still do.

    Example:
        >>> import torch
        >>> from infogail_trl.modules.networks import AuxSubset, StateBody
        >>> body = AuxSubset(StateBody(state_shape=(4,), extra_dims=(2, 3), out_dim=1),
        ...                  index=[0, 5], aux_dim=6)
        >>> body(torch.zeros(7, 4), torch.zeros(7, 6), torch.zeros(7, 3)).shape
        torch.Size([7, 1])
    """

    def __init__(self, body: nn.Module, *, index: Sequence[int], aux_dim: int) -> None:
        super().__init__(body, index=[index], dims=[aux_dim], names=["aux"])

    @property
    def aux_dim(self) -> int:
        """The size of the aux vector it reads from."""
        return self.dims[0]

    @property
    def index(self) -> torch.Tensor:
        """The aux entries it reads."""
        return self.index_0


class StandardizedVectors(nn.Module):
    """A body whose vector inputs are standardized: ``body(state, (v_i - loc_i) / scale_i, ...)``.

    ``loc`` and ``scale`` are buffers (saved with the weights, untouched by optimizers and by
    the WGAN critic's weight clipping), identity until :meth:`fit` sets them to the per-entry
    mean and sd of reference data (e.g. the expert's aux and actions). Under weight clipping a
    narrow input (speed / 30 has an sd of 0.027 over the turn demonstrations) moves D's
    score by almost nothing; standardized, a 1-sd change is as large an input as any other
    entry's. An entry constant in the data keeps scale 1. (torchrl's ``ObservationNorm``
    rewrites a tensordict entry for every reader, with one loc/scale for all its keys; this
    one is private to the body it wraps, one statistic per entry of each vector.)

    Example:
        >>> import torch
        >>> from infogail_trl.modules.networks import StandardizedVectors, StateBody
        >>> body = StandardizedVectors(StateBody(state_shape=(4,), extra_dims=(2, 3), out_dim=1),
        ...                            dims=(2, 3))
        >>> body.fit(torch.randn(100, 2) * 5, torch.randn(100, 3))
        >>> body(torch.zeros(7, 4), torch.zeros(7, 2), torch.zeros(7, 3)).shape
        torch.Size([7, 1])
    """

    def __init__(self, body: nn.Module, *, dims: Sequence[int]) -> None:
        super().__init__()
        self.body = body
        self.dims = tuple(int(d) for d in dims)
        if not self.dims or min(self.dims) < 1:
            raise ValueError(f"StandardizedVectors: dims must be positive sizes, got {dims}")
        self.register_buffer("loc", torch.zeros(sum(self.dims)))
        self.register_buffer("scale", torch.ones(sum(self.dims)))

    @property
    def head(self) -> nn.Module:
        """The wrapped body's output layer."""
        return self.body.head

    def _check(self, vectors: Sequence[torch.Tensor]) -> None:
        got = tuple(int(v.shape[-1]) for v in vectors)
        if got != self.dims:
            raise ValueError(
                f"StandardizedVectors: expected vectors ending in dims {self.dims}, got "
                f"{[tuple(v.shape) for v in vectors]}"
            )

    @torch.no_grad()
    def fit(self, *vectors: torch.Tensor) -> None:
        """Set ``loc``/``scale`` to the mean and sd of each entry over all leading dims."""
        self._check(vectors)
        flat = torch.cat([v.reshape(-1, v.shape[-1]).to(self.loc) for v in vectors], dim=-1)
        finite = bool(torch.isfinite(flat).all())
        if flat.shape[0] < 2 or not finite:
            raise ValueError(
                f"StandardizedVectors.fit: need >= 2 finite rows, got {flat.shape[0]} rows"
                + ("" if finite else " with non-finite values")
            )
        std = flat.std(dim=0)
        self.loc.copy_(flat.mean(dim=0))
        self.scale.copy_(torch.where(std > 0, std.clamp_min(1e-3), torch.ones_like(std)))

    def forward(self, state: torch.Tensor, *vectors: torch.Tensor) -> torch.Tensor:
        self._check(vectors)
        locs, scales = self.loc.split(self.dims), self.scale.split(self.dims)
        return self.body(
            state,
            *(
                (v - m.to(v.dtype)) / s.to(v.dtype)
                for v, m, s in zip(vectors, locs, scales, strict=True)
            ),
        )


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
    layout: str = "concat",
    aux_index: Sequence[int] | None = None,
    input_index: Sequence[int] | None = None,
    standardize_vectors: bool = False,
    **body_kwargs,
) -> tuple[Body | InputSubset | StandardizedVectors, list[NestedKey]]:
    """The body of ``f(s, [aux], x)`` and its in_keys, shared by the four network builders.

    ``s`` is a vector (``observation_dim``) or an image / feature map (``observation_shape``);
    ``x`` is the code (policy, value) or the action (critic, posterior), the last input (the
    one added in with ``layout="additive"``). ``aux_index``: read only these aux entries
    (:class:`AuxSubset`; ``None``: all); ``input_index``: read only these entries of ``x``
    (both: :class:`InputSubset`). ``standardize_vectors``: aux and ``x`` standardized
    (:class:`StandardizedVectors`, identity until fitted).
    """
    if aux_index is not None and not aux_dim:
        raise ValueError(f"aux_index {list(aux_index)} given, but the inputs have no aux vector")
    if (observation_dim is None) == (observation_shape is None):
        raise ValueError("give exactly one of observation_dim (vector) or observation_shape")
    state_shape = (
        (int(observation_dim),)
        if observation_dim is not None
        else tuple(int(s) for s in observation_shape)
    )
    read_dim = aux_dim if aux_index is None else len(aux_index)
    read_input = input_dim if input_index is None else len(input_index)
    body = body_class(layout)(
        state_shape=state_shape,
        extra_dims=([read_dim] if aux_dim else []) + [read_input],
        out_dim=out_dim,
        **body_kwargs,
    )
    if input_index is not None:
        dims = ([aux_dim] if aux_dim else []) + [input_dim]
        index = ([aux_index] if aux_dim else []) + [input_index]
        names = (["aux"] if aux_dim else []) + [str(input_key)]
        body = InputSubset(body, index=index, dims=dims, names=names)
    elif aux_index is not None:
        body = AuxSubset(body, index=aux_index, aux_dim=aux_dim)
    if standardize_vectors:
        body = StandardizedVectors(body, dims=([aux_dim] if aux_dim else []) + [input_dim])
    in_keys = [observation_key] + ([aux_key] if aux_dim else []) + [input_key]
    return body, in_keys

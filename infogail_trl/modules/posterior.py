"""The posterior Q(c | s, a), and the scoring of log Q(c | s, a) shared by rewards and losses.

:class:`Posterior` is ours (softmax over discrete codes, factored Gaussian for continuous ones);
:func:`posterior_log_prob` scores *any* TensorDictModule that writes logits (discrete codes) or a
log-probability (continuous codes), with errors that name the caller, the module, the key and the
expected shape. :class:`~infogail_trl.transforms.PosteriorReward` and
:class:`~infogail_trl.objectives.PosteriorLoss` both call it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from infogail_trl.modules.networks import Body, state_body

__all__ = [
    "InputKeyError",
    "Posterior",
    "categorical_log_prob",
    "describe_module",
    "make_posterior",
    "module_inputs",
    "posterior_log_prob",
    "resolve_posterior_keys",
]

DEFAULT_LOGITS_KEY = "posterior_logits"


class Posterior(TensorDictModuleBase):
    """Q(c | s, a), separate from the critic (paper, section 3.3).

    Discrete codes: writes ``posterior_logits`` ``[..., K]`` (:attr:`logits_key`). Continuous
    codes: writes ``posterior_loc`` and ``posterior_scale``, and, when the input holds the code
    ``latent_key``, ``posterior_log_prob`` ``[...]`` (:attr:`log_prob_key`).
    :meth:`log_prob` scores the code in ``latent_key``; :meth:`predict` gives the most likely code
    index (discrete). :func:`make_posterior` builds one from the task's shapes.

    Example (continuous codes; :func:`make_posterior` shows the discrete ones):
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_posterior
        >>> q = make_posterior(observation_dim=4, action_dim=2, latent_dim=2, discrete=False)
        >>> out = q(TensorDict(observation=torch.zeros(5, 4), action=torch.zeros(5, 2),
        ...                    latent=torch.zeros(5, 2), batch_size=[5]))
        >>> out["posterior_loc"].shape, bool((out["posterior_scale"] > 0).all())
        (torch.Size([5, 2]), True)
        >>> out["posterior_log_prob"].shape
        torch.Size([5])
    """

    def __init__(
        self,
        body: Body,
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
        # The keys that posterior_log_prob reads (one of the two is None).
        self.logits_key: NestedKey | None = DEFAULT_LOGITS_KEY if discrete else None
        self.log_prob_key: NestedKey | None = None if discrete else "posterior_log_prob"
        if discrete:
            self.out_keys = [DEFAULT_LOGITS_KEY]
        else:
            self.out_keys = ["posterior_loc", "posterior_scale", "posterior_log_prob"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if k not in tensordict.keys(True)]
        if missing:
            raise KeyError(f"Posterior: missing input keys {missing}")
        out = self.body(*(tensordict.get(k) for k in self.in_keys))
        if self.discrete:
            tensordict.set(DEFAULT_LOGITS_KEY, out)
        else:
            loc, log_scale = out.chunk(2, dim=-1)
            tensordict.set("posterior_loc", loc)
            tensordict.set("posterior_scale", log_scale.clamp(-5.0, 2.0).exp())
            c = tensordict.get(self.latent_key, None)
            if c is not None:
                tensordict.set("posterior_log_prob", self.log_prob_from_outputs(tensordict, c))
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
            return categorical_log_prob(outputs.get(DEFAULT_LOGITS_KEY), c)
        loc, scale = outputs.get("posterior_loc"), outputs.get("posterior_scale")
        z = (c - loc) / scale
        return (-0.5 * z.pow(2) - scale.log() - 0.5 * math.log(2 * math.pi)).sum(-1)

    @torch.no_grad()
    def predict(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The most likely code index under Q (discrete codes), shape ``[...]``."""
        if not self.discrete:
            raise ValueError("Posterior.predict: only defined for discrete codes")
        return self(tensordict.select(*self.in_keys)).get(DEFAULT_LOGITS_KEY).argmax(-1)


def categorical_log_prob(logits: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """``sum(c * log_softmax(logits))`` over the last dim: log Q(c) for a one-hot ``c``.

    A soft code (e.g. ``[0.5, 0.5]``) gives minus the cross-entropy.

    Example:
        >>> import torch
        >>> from infogail_trl.modules.posterior import categorical_log_prob
        >>> categorical_log_prob(torch.zeros(2, 4), torch.eye(4)[[0, 3]]).exp()
        tensor([0.2500, 0.2500])
    """
    return (c * logits.log_softmax(-1)).sum(-1)


class InputKeyError(KeyError):
    """A ``KeyError`` whose message prints as written (no repr quoting of the keys it names)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def describe_module(module: TensorDictModuleBase) -> str:
    """A short name of a TensorDictModule for error messages: its class and keys.

    Example:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from infogail_trl.modules.posterior import describe_module
        >>> describe_module(TensorDictModule(torch.nn.Identity(), in_keys=["x"], out_keys=["y"]))
        "TensorDictModule(in_keys=['x'], out_keys=['y'])"
    """
    in_keys = list(getattr(module, "in_keys", []))
    out_keys = list(getattr(module, "out_keys", []))
    return f"{type(module).__name__}(in_keys={in_keys}, out_keys={out_keys})"


def module_inputs(
    module: TensorDictModuleBase,
    tensordict: TensorDictBase,
    keys: Sequence[NestedKey],
    *,
    owner: str,
    role: str,
    what: str = "",
) -> TensorDictBase:
    """``tensordict.select(*keys)``, or an :class:`InputKeyError` naming ``owner``, module, keys.

    ``role`` names the module (``"critic"``, ``"posterior"``) and ``what`` the batch (e.g.
    ``"expert"``) in the message.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from infogail_trl.modules.posterior import module_inputs
        >>> m = TensorDictModule(torch.nn.Linear(2, 1), in_keys=["x"], out_keys=["y"])
        >>> module_inputs(m, TensorDict(z=torch.zeros(3, 2), batch_size=[3]), m.in_keys,
        ...               owner="Demo", role="critic")
        Traceback (most recent call last):
        ...
        infogail_trl.modules.posterior.InputKeyError: Demo: the critic TensorDictModule(in_keys=['x'], out_keys=['y']) needs ['x'], absent from the tensordict (it has ['z'])
    """  # noqa: E501
    present = tensordict.keys(True)
    missing = [k for k in keys if k not in present]
    if missing:
        batch = f"{what} tensordict" if what else "tensordict"
        raise InputKeyError(
            f"{owner}: the {role} {describe_module(module)} needs {missing}, absent from the "
            f"{batch} (it has {sorted(map(str, tensordict.keys(True, True)))})"
        )
    return tensordict.select(*keys)


def resolve_posterior_keys(
    posterior: TensorDictModuleBase,
    *,
    latent_key: NestedKey | None = None,
    logits_key: NestedKey | None = None,
    log_prob_key: NestedKey | None = None,
    owner: str,
) -> tuple[NestedKey, NestedKey | None, NestedKey | None]:
    """``(latent_key, logits_key, log_prob_key)`` for ``posterior``: exactly one of the last two.

    Keys left ``None`` come from the module's attributes of the same names (as on
    :class:`Posterior`), else ``latent_key="latent"`` and ``logits_key="posterior_logits"``.
    The key that will be read must be one of the module's ``out_keys``.

    Example:
        >>> from infogail_trl.modules import make_posterior
        >>> from infogail_trl.modules.posterior import resolve_posterior_keys
        >>> q = make_posterior(observation_dim=10, action_dim=2, latent_dim=2, discrete=False)
        >>> resolve_posterior_keys(q, owner="Demo")
        ('latent', None, 'posterior_log_prob')
    """
    if not isinstance(posterior, TensorDictModuleBase):
        raise TypeError(
            f"{owner}: the posterior must be a TensorDictModule (with in_keys and out_keys), got "
            f"{type(posterior).__name__}"
        )
    if logits_key is not None and log_prob_key is not None:
        raise ValueError(
            f"{owner}: pass logits_key (a posterior that writes logits, discrete codes) or "
            f"log_prob_key (one that writes log Q(c | s, a) itself), not both; got "
            f"logits_key={logits_key!r}, log_prob_key={log_prob_key!r}"
        )
    if latent_key is None:
        latent_key = getattr(posterior, "latent_key", "latent")
    if logits_key is None and log_prob_key is None:
        logits_key = getattr(posterior, "logits_key", None)
        log_prob_key = getattr(posterior, "log_prob_key", None)
        if log_prob_key is not None:
            logits_key = None
        elif logits_key is None:
            logits_key = DEFAULT_LOGITS_KEY
    key = log_prob_key if log_prob_key is not None else logits_key
    if unravel_key(key) not in [unravel_key(k) for k in posterior.out_keys]:
        option = "log_prob_key" if log_prob_key is not None else "logits_key"
        raise ValueError(
            f"{owner}: the posterior {describe_module(posterior)} does not write {key!r} "
            f"({option}); pass logits_key=<its logits key> (discrete codes) or "
            f"log_prob_key=<its log-probability key> (continuous codes)"
        )
    return latent_key, logits_key, log_prob_key


def posterior_log_prob(
    posterior: TensorDictModuleBase,
    tensordict: TensorDictBase,
    *,
    latent_key: NestedKey,
    logits_key: NestedKey | None,
    log_prob_key: NestedKey | None,
    owner: str,
) -> tuple[torch.Tensor, TensorDictBase]:
    """log Q(c | s, a) of the code ``latent_key``, shape ``tensordict.batch_size``, and the outputs.

    The module reads its ``in_keys`` and the code (a copy: ``tensordict`` is not written to).
    With ``log_prob_key`` its output there is the log-probability (``[...]`` or ``[..., 1]``);
    otherwise ``logits_key`` holds logits ``[..., K]`` for a ``K``-dim one-hot code and
    log Q = ``sum(c * log_softmax(logits))`` (:func:`categorical_log_prob`). Missing keys and
    wrong shapes raise an error naming ``owner``, the module, the key and the expected shape.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from infogail_trl.modules.posterior import posterior_log_prob
        >>> q = TensorDictModule(torch.nn.Linear(2, 3), in_keys=["observation"],
        ...                      out_keys=["logits"])
        >>> td = TensorDict(observation=torch.zeros(4, 2), latent=torch.eye(3)[[0, 1, 2, 0]],
        ...                 batch_size=[4])
        >>> log_q, _ = posterior_log_prob(q, td, latent_key="latent", logits_key="logits",
        ...                               log_prob_key=None, owner="Demo")
        >>> log_q.shape
        torch.Size([4])
    """
    keys = list(posterior.in_keys)
    if latent_key not in keys:
        keys.append(latent_key)
    inputs = module_inputs(posterior, tensordict, keys, owner=owner, role="posterior")
    c = inputs.get(latent_key)
    outputs = posterior(inputs)
    key = log_prob_key if log_prob_key is not None else logits_key
    value = outputs.get(key, None)
    if value is None:
        raise InputKeyError(
            f"{owner}: the posterior {describe_module(posterior)} did not write {key!r} (it "
            f"wrote {sorted(map(str, outputs.keys(True, True)))}); pass logits_key= or "
            "log_prob_key="
        )
    batch = tuple(tensordict.batch_size)
    if log_prob_key is not None:
        if tuple(value.shape) == (*batch, 1):
            value = value.squeeze(-1)
        if tuple(value.shape) != batch:
            raise ValueError(
                f"{owner}: the posterior {describe_module(posterior)} wrote {key!r} of shape "
                f"{tuple(value.shape)}; expected {batch} or {(*batch, 1)} (one log Q(c | s, a) "
                "per pair)"
            )
        return value, outputs
    if value.shape != c.shape:
        raise ValueError(
            f"{owner}: the posterior {describe_module(posterior)} wrote {key!r} of shape "
            f"{tuple(value.shape)}; expected {tuple(c.shape)}: one logit per dim of the code "
            f"{latent_key!r} ([..., {c.shape[-1]}])"
        )
    return categorical_log_prob(value, c), outputs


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
    aux_index: Sequence[int] | None = None,
    action_index: Sequence[int] | None = None,
) -> Posterior:
    """Build Q(c | s, a).

    ``aux_index`` / ``action_index``: Q reads only these entries of the aux vector / the action
    (:class:`~infogail_trl.modules.networks.InputSubset`; ``None``: all of it).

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
        aux_index=aux_index,
        input_index=action_index,
    )
    return Posterior(
        body, in_keys=in_keys, latent_dim=latent_dim, discrete=discrete, latent_key=latent_key
    )

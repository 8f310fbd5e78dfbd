"""Trust Region Policy Optimization (Schulman et al., 2015) for TorchRL actors.

TorchRL ships PPO but no TRPO. This module adds the two pieces a TRPO update needs:

- :class:`TRPOLoss`, a :class:`~torchrl.objectives.LossModule` that returns the importance-weighted
  surrogate (``loss_objective``), the exact KL divergence between the stored (behaviour) Gaussian
  policy and the current one (``kl``) and the policy entropy;
- :func:`trpo_step`, the natural-gradient update: conjugate gradient on Fisher-vector products
  (Hessian-vector products of the KL), a step scaled to the trust region and a backtracking line
  search that enforces ``KL <= max_kl`` and a real improvement of the surrogate.

The policy is a :class:`~torchrl.modules.ProbabilisticActor` whose distribution is a diagonal
Gaussian, possibly pushed through a bijection (``Normal``, ``IndependentNormal``, ``TanhNormal``).
The KL is computed in closed form between the underlying Gaussians; it is the KL of the action
distributions too, because the KL is invariant under a common bijection such as ``tanh``.
The value function is not touched: step it separately.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    dispatch,
)
from tensordict.utils import NestedKey
from torch import distributions as d
from torch.nn.utils import parameters_to_vector
from torchrl.envs.utils import set_exploration_type
from torchrl.modules.distributions.utils import has_analytic_entropy
from torchrl.objectives.common import LossModule

__all__ = ["TRPOLoss", "trpo_step", "conjugate_gradient", "make_fisher_vector_product"]


@dataclass
class _FixedTerms:
    """Quantities of a batch that do not depend on the current parameters."""

    batch_shape: torch.Size
    advantage: torch.Tensor  # [*B], normalised if asked
    old_log_prob: torch.Tensor  # [*B]
    old_loc: torch.Tensor  # root-Gaussian location of the behaviour policy
    old_scale: torch.Tensor
    action: torch.Tensor | TensorDictBase
    mask: torch.Tensor | None  # [*B] bool, or None when every position counts


@dataclass
class _PolicyTerms:
    """Quantities computed by running the current actor on the batch."""

    dist: d.Distribution
    log_prob: torch.Tensor  # [*B]
    loc: torch.Tensor
    scale: torch.Tensor


def _sum_to_batch(x: torch.Tensor, batch_ndim: int) -> torch.Tensor:
    """Sums the trailing (event) dims of ``x`` so that only the ``batch_ndim`` leading dims stay."""
    if x.ndim > batch_ndim:
        return x.flatten(batch_ndim).sum(-1)
    return x


def _root_gaussian(dist: d.Distribution) -> tuple[torch.Tensor, torch.Tensor]:
    """Location and scale of the Gaussian under ``Independent``/``TransformedDistribution``."""
    base = dist
    while not isinstance(base, d.Normal):
        if isinstance(base, (d.Independent, d.TransformedDistribution)):
            base = base.base_dist
        else:
            raise TypeError(
                f"TRPOLoss: the actor's distribution {type(dist).__name__} is not a diagonal "
                "Gaussian (Normal, IndependentNormal, or a Gaussian under a bijection such as "
                f"TanhNormal); found {type(base).__name__} underneath."
            )
    return base.loc, base.scale


def _diag_gaussian_kl(
    loc0: torch.Tensor,
    scale0: torch.Tensor,
    loc1: torch.Tensor,
    scale1: torch.Tensor,
    batch_ndim: int,
) -> torch.Tensor:
    """KL(N(loc0, scale0^2) || N(loc1, scale1^2)) of diagonal Gaussians, summed over event dims."""
    loc0, scale0, loc1, scale1 = torch.broadcast_tensors(loc0, scale0, loc1, scale1)
    var0 = scale0.pow(2)
    var1 = scale1.pow(2)
    kl = torch.log(scale1) - torch.log(scale0) + (var0 + (loc0 - loc1).pow(2)) / (2 * var1) - 0.5
    return _sum_to_batch(kl, batch_ndim)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return x.mean()
    # select rather than multiply: padded positions may hold non-finite values
    x = torch.where(mask, x, torch.zeros_like(x))
    return x.sum() / mask.sum().clamp_min(1)


class TRPOLoss(LossModule):
    """The TRPO surrogate and trust-region KL of a Gaussian TorchRL actor.

    Reads, for each sample of the batch, the advantage, the action and what the behaviour policy
    wrote when it acted (its log-probability and the ``loc``/``scale`` of its distribution), and
    returns:

    - ``loss_objective``: ``-mean(exp(logp_new - logp_old) * advantage)``;
    - ``kl``: ``mean KL(old || new)``, exact, between the stored and the current diagonal
      Gaussians (detached, for logging; :func:`trpo_step` enforces it);
    - ``entropy``: mean entropy of the current policy (closed form when the distribution has
      one, otherwise the importance-weighted estimate ``mean(-ratio * logp_new)`` on the stored
      actions) and ``loss_entropy = -entropy_coeff * entropy`` when ``entropy_coeff != 0``.

    Means skip positions marked invalid by :attr:`loss_mask_key` (torchrl's
    ``("collector", "mask")`` / ``"shifted_valid"`` by default). The advantage is not computed
    here: run a value estimator (e.g. :class:`~torchrl.objectives.value.GAE`) first. Use
    :func:`trpo_step` for the update; the loss can also be minimised with any optimiser.

    Args:
        actor_network: a :class:`~torchrl.modules.ProbabilisticActor` (or any
            :class:`~tensordict.nn.ProbabilisticTensorDictSequential`) with a Gaussian
            distribution built from ``loc``/``scale``.

    Keyword Args:
        entropy_coeff: weight of the entropy bonus (``0`` leaves ``loss_entropy`` out).
        normalize_advantage: standardise the advantage over the (valid part of the) batch.

    Keys (``set_keys``): ``advantage`` ("advantage"), ``action`` ("action"), ``sample_log_prob``
    ("action_log_prob"), ``loc`` ("loc"), ``scale`` ("scale"): where the behaviour policy's
    values are stored in the batch. The action and log-prob keys default to the actor's own.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import IndependentNormal, ProbabilisticActor
        >>> from infogail_trl.objectives.trpo import TRPOLoss, trpo_step
        >>> net = torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=IndependentNormal,
        ...     return_log_prob=True)
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # as a collector
        ...     batch = actor(TensorDict({"observation": torch.randn(64, 3)}, [64]))
        >>> batch["advantage"] = torch.randn(64, 1)
        >>> loss = TRPOLoss(actor)
        >>> out = loss(batch)
        >>> sorted(out.keys())
        ['entropy', 'kl', 'loss_objective']
        >>> stats = trpo_step(loss, batch, max_kl=0.01)
        >>> stats["kl"] <= 0.01
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys of :class:`TRPOLoss`.

        Attributes:
            advantage: the advantage of each sample. Defaults to ``"advantage"``.
            action: the action taken. Defaults to ``"action"``.
            sample_log_prob: the behaviour policy's log-probability of the action.
                Defaults to ``"action_log_prob"``.
            loc: the behaviour policy's ``loc`` distribution parameter. Defaults to ``"loc"``.
            scale: the behaviour policy's ``scale`` distribution parameter.
                Defaults to ``"scale"``.
        """

        advantage: NestedKey = "advantage"
        action: NestedKey = "action"
        sample_log_prob: NestedKey = "action_log_prob"
        loc: NestedKey = "loc"
        scale: NestedKey = "scale"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = None
    _schedulable_buffers = frozenset({"entropy_coeff"})

    actor_network: ProbabilisticTensorDictSequential

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        *,
        entropy_coeff: float = 0.0,
        normalize_advantage: bool = True,
    ) -> None:
        if not isinstance(
            actor_network, (ProbabilisticTensorDictSequential, ProbabilisticTensorDictModule)
        ):
            raise TypeError(
                "TRPOLoss: actor_network must be a ProbabilisticTensorDictSequential (e.g. a "
                f"torchrl ProbabilisticActor), got {type(actor_network).__name__}."
            )
        if not math.isfinite(float(entropy_coeff)):
            raise ValueError(f"TRPOLoss: entropy_coeff must be finite, got {entropy_coeff}.")
        self._in_keys = None
        self._out_keys = None
        super().__init__()
        self.actor_network = actor_network
        self.register_coeff_buffer("entropy_coeff", float(entropy_coeff))
        self._entropy_bonus = float(entropy_coeff) != 0.0
        self.normalize_advantage = bool(normalize_advantage)
        self._dist_module = self._find_dist_module(actor_network)
        # default the action / log-prob / loc / scale keys to the ones the actor writes
        keys = {}
        log_prob_keys = getattr(actor_network, "log_prob_keys", None)
        sample_keys = getattr(actor_network, "dist_sample_keys", None)
        if log_prob_keys and len(log_prob_keys) == 1:
            keys["sample_log_prob"] = log_prob_keys[0]
        if sample_keys and len(sample_keys) == 1:
            keys["action"] = sample_keys[0]
        for name, key in zip(self._dist_module.dist_keys, self._dist_module.in_keys, strict=True):
            if name in ("loc", "scale"):
                keys[name] = key
        self.set_keys(**keys)

    @staticmethod
    def _find_dist_module(actor: torch.nn.Module) -> ProbabilisticTensorDictModule:
        for module in reversed(list(actor.modules())):
            if isinstance(module, ProbabilisticTensorDictModule):
                return module
        raise TypeError(
            "TRPOLoss: no ProbabilisticTensorDictModule found in the actor; it must end with a "
            "distribution module such as torchrl's ProbabilisticActor."
        )

    @property
    def functional(self) -> bool:
        # the actor is used with its own parameters: trpo_step updates them in place
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = list(self.actor_network.in_keys)
        for key in (
            self.tensor_keys.advantage,
            self.tensor_keys.action,
            self.tensor_keys.sample_log_prob,
            *(source for _, source, _ in self._behaviour_params()),
        ):
            if key not in keys:
                keys.append(key)
        self._in_keys = keys

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[NestedKey]:
        if self._out_keys is None:
            keys = ["loss_objective", "kl", "entropy"]
            if self._entropy_bonus:
                keys.append("loss_entropy")
            self._out_keys = keys
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values: list[NestedKey]) -> None:
        self._out_keys = values

    def _behaviour_params(self) -> list[tuple[NestedKey, NestedKey, str]]:
        """(distribution-module input key, where the batch stores its old value, kwarg name)."""
        module = getattr(self, "_dist_module", None)
        if module is None:
            return []
        return [
            (key, getattr(self.tensor_keys, name) if name in ("loc", "scale") else key, name)
            for name, key in zip(module.dist_keys, module.in_keys, strict=True)
        ]

    @staticmethod
    def _get(tensordict: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"TRPOLoss: the batch has no {key!r} entry ({what}). Present keys: "
                f"{sorted(map(str, tensordict.keys(True, True)))}. Rename with loss.set_keys(...)."
            )
        return value

    def _valid_mask(
        self, tensordict: TensorDictBase, batch_shape: torch.Size
    ) -> torch.Tensor | None:
        mask = None
        for key in self._loss_mask_keys():
            value = tensordict.get(key, None)
            if value is None:
                continue
            value = value.bool()
            while value.ndim > len(batch_shape) and value.shape[-1] == 1:
                value = value.squeeze(-1)
            if value.shape != batch_shape:
                raise ValueError(
                    f"TRPOLoss: mask {key!r} has shape {tuple(value.shape)}, expected the batch "
                    f"shape {tuple(batch_shape)} (optionally with a trailing 1)."
                )
            mask = value if mask is None else mask & value
        return mask

    def _fixed_terms(self, tensordict: TensorDictBase) -> _FixedTerms:
        batch_shape = tensordict.batch_size
        nb = len(batch_shape)
        keys = self.tensor_keys
        advantage = self._get(tensordict, keys.advantage, "the advantage; run GAE first")
        if advantage.shape == batch_shape + (1,):
            advantage = advantage.squeeze(-1)
        elif advantage.shape != batch_shape:
            raise ValueError(
                f"TRPOLoss: advantage {keys.advantage!r} has shape {tuple(advantage.shape)}, "
                f"expected the batch shape {tuple(batch_shape)} or {tuple(batch_shape) + (1,)}."
            )
        advantage = advantage.detach()
        old_log_prob = self._get(
            tensordict, keys.sample_log_prob, "the behaviour policy's log-prob of the action"
        ).detach()
        if old_log_prob.shape[:nb] != batch_shape:
            raise ValueError(
                f"TRPOLoss: log-prob {keys.sample_log_prob!r} has shape "
                f"{tuple(old_log_prob.shape)}, expected it to start with the batch shape "
                f"{tuple(batch_shape)}."
            )
        old_log_prob = _sum_to_batch(old_log_prob, nb)
        if not advantage.is_floating_point():
            advantage = advantage.to(old_log_prob.dtype)
        action = self._get(tensordict, keys.action, "the action taken").detach()
        mask = self._valid_mask(tensordict, batch_shape)
        if mask is not None:
            # padded positions may hold anything (nan, -inf): replace them before they meet a
            # gradient, where a 0 * nan would poison the valid positions too
            advantage = torch.where(mask, advantage, torch.zeros_like(advantage))
            old_log_prob = torch.where(mask, old_log_prob, torch.zeros_like(old_log_prob))
        if self.normalize_advantage and advantage.numel() > 1:
            mean = _masked_mean(advantage, mask)
            std = _masked_mean((advantage - mean).pow(2), mask).sqrt()
            advantage = (advantage - mean) / std.clamp_min(1e-6)
        # rebuild the behaviour distribution from the stored parameters
        params = TensorDict({}, batch_size=batch_shape, device=tensordict.device)
        for key, source, name in self._behaviour_params():
            value = self._get(tensordict, source, "a stored distribution parameter").detach()
            if mask is not None and name in ("loc", "scale"):
                # padded positions may hold zeros: give them a valid (ignored) Gaussian
                valid = mask.reshape(mask.shape + (1,) * (value.ndim - nb))
                value = torch.where(valid, value, torch.full_like(value, float(name == "scale")))
            params.set(key, value)
        old_loc, old_scale = _root_gaussian(self._dist_module.get_dist(params))
        return _FixedTerms(
            batch_shape=batch_shape,
            advantage=advantage,
            old_log_prob=old_log_prob,
            old_loc=old_loc.detach(),
            old_scale=old_scale.detach(),
            action=action,
            mask=mask,
        )

    def _policy_terms(self, tensordict: TensorDictBase, fixed: _FixedTerms) -> _PolicyTerms:
        # shallow copy: the actor writes its new loc/scale without overwriting the stored ones
        dist = self.actor_network.get_dist(tensordict.copy())
        log_prob = _sum_to_batch(dist.log_prob(fixed.action), len(fixed.batch_shape))
        if fixed.mask is not None:
            log_prob = torch.where(fixed.mask, log_prob, torch.zeros_like(log_prob))
        loc, scale = _root_gaussian(dist)
        return _PolicyTerms(dist=dist, log_prob=log_prob, loc=loc, scale=scale)

    def _entropy(self, policy: _PolicyTerms, ratio: torch.Tensor, nb: int) -> torch.Tensor:
        if has_analytic_entropy(policy.dist):
            entropy = _sum_to_batch(policy.dist.entropy(), nb)
            return entropy.expand(ratio.shape)
        # importance-weighted estimate on the stored actions: E_old[ratio * -logp] = H(new);
        # deterministic given the batch, so the line search sees a fixed function
        return -ratio * policy.log_prob

    def _terms(
        self, fixed: _FixedTerms, policy: _PolicyTerms
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(mean surrogate gain, mean entropy, mean KL(old || new)), all differentiable."""
        nb = len(fixed.batch_shape)
        ratio = torch.exp(policy.log_prob - fixed.old_log_prob)
        gain = _masked_mean(ratio * fixed.advantage, fixed.mask)
        entropy = _masked_mean(self._entropy(policy, ratio, nb), fixed.mask)
        kl = _diag_gaussian_kl(fixed.old_loc, fixed.old_scale, policy.loc, policy.scale, nb)
        return gain, entropy, _masked_mean(kl, fixed.mask)

    def _surrogate(self, gain: torch.Tensor, entropy: torch.Tensor) -> torch.Tensor:
        """What TRPO maximises: ``-(loss_objective + loss_entropy)``."""
        if self._entropy_bonus:
            return gain + self.entropy_coeff * entropy
        return gain

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Computes ``loss_objective``, ``kl``, ``entropy`` (and ``loss_entropy``)."""
        fixed = self._fixed_terms(tensordict)
        policy = self._policy_terms(tensordict, fixed)
        gain, entropy, kl = self._terms(fixed, policy)
        out = TensorDict(
            {"loss_objective": -gain, "kl": kl.detach(), "entropy": entropy.detach()},
            batch_size=[],
        )
        if self._entropy_bonus:
            out.set("loss_entropy", -self.entropy_coeff * entropy)
        return out


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    *,
    iters: int = 10,
    residual_tol: float = 1e-10,
) -> torch.Tensor:
    """Solves ``A x = b`` for a symmetric positive-definite ``A`` given as ``matvec(v) = A v``.

    Starts from ``x = 0`` and stops after ``iters`` iterations or when the squared residual
    norm falls below ``residual_tol``.

    Example:
        >>> import torch
        >>> A = torch.tensor([[4.0, 1.0], [1.0, 3.0]])
        >>> b = torch.tensor([1.0, 2.0])
        >>> x = conjugate_gradient(lambda v: A @ v, b, iters=2)
        >>> torch.allclose(A @ x, b, atol=1e-5)
        True
    """
    if b.ndim != 1:
        raise ValueError(f"conjugate_gradient: b must be a vector, got shape {tuple(b.shape)}.")
    if iters < 1:
        raise ValueError(f"conjugate_gradient: iters must be >= 1, got {iters}.")
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = r.dot(r)
    for _ in range(iters):
        if rr <= residual_tol:
            break
        ap = matvec(p)
        pap = p.dot(ap)
        if pap <= 0:  # not positive definite along p (or p == 0): keep what we have
            break
        alpha = rr / pap
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = r.dot(r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def _trainable_params(loss: TRPOLoss) -> list[torch.nn.Parameter]:
    if not isinstance(loss, TRPOLoss):
        raise TypeError(f"expected a TRPOLoss, got {type(loss).__name__}.")
    params = [p for p in loss.actor_network.parameters() if p.requires_grad]
    if not params:
        raise ValueError("TRPO: the actor has no trainable parameters (requires_grad=True).")
    return params


def _set_flat(params: list[torch.nn.Parameter], vector: torch.Tensor) -> None:
    """Copies ``vector`` into ``params`` in place (storage kept: shared references stay valid)."""
    offset = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            p.copy_(vector[offset : offset + n].view_as(p))
            offset += n


def _flat_grad(
    output: torch.Tensor,
    params: list[torch.nn.Parameter],
    *,
    retain_graph: bool = False,
    create_graph: bool = False,
) -> torch.Tensor:
    grads = torch.autograd.grad(
        output, params, retain_graph=retain_graph, create_graph=create_graph, allow_unused=True
    )
    return torch.cat(
        [
            (torch.zeros_like(p) if g is None else g).reshape(-1)
            for g, p in zip(grads, params, strict=True)
        ]
    )


def _fvp_from_policy(
    loss: TRPOLoss, fixed: _FixedTerms, policy: _PolicyTerms, params: list[torch.nn.Parameter]
) -> Callable[[torch.Tensor], torch.Tensor]:
    nb = len(fixed.batch_shape)
    # KL of the current policy against a detached copy of itself: zero, with zero gradient, and
    # its Hessian at this point is the Fisher information of the policy over the batch
    kl = _diag_gaussian_kl(policy.loc.detach(), policy.scale.detach(), policy.loc, policy.scale, nb)
    kl = _masked_mean(kl, fixed.mask)
    grad_kl = (
        _flat_grad(kl, params, retain_graph=True, create_graph=True) if kl.requires_grad else None
    )
    if grad_kl is None or not grad_kl.requires_grad:  # the KL does not depend on the parameters

        def fvp(vector: torch.Tensor) -> torch.Tensor:
            return torch.zeros_like(vector)

        return fvp

    def fvp(vector: torch.Tensor) -> torch.Tensor:
        return _flat_grad(grad_kl.dot(vector.detach()), params, retain_graph=True).detach()

    return fvp


def _natural_direction(
    loss: TRPOLoss,
    fixed: _FixedTerms,
    policy: _PolicyTerms,
    params: list[torch.nn.Parameter],
    grad: torch.Tensor,
    damping: float,
    cg_iters: int,
) -> tuple[torch.Tensor, float]:
    """CG solution ``x`` of ``(F + damping I) x = grad`` and the curvature ``x^T F x``."""
    fvp = _fvp_from_policy(loss, fixed, policy, params)
    step_dir = conjugate_gradient(lambda v: fvp(v) + damping * v, grad, iters=cg_iters)
    return step_dir, step_dir.dot(fvp(step_dir)).item()


def make_fisher_vector_product(
    loss: TRPOLoss, batch: TensorDictBase, *, damping: float = 0.0
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Returns ``v -> (F + damping I) v``, ``F`` the Fisher matrix of the actor on ``batch``.

    ``F`` is the Hessian, at the current parameters, of the mean KL between the policy and a
    detached copy of itself, over the actor's trainable parameters (flattened in
    ``actor.parameters()`` order). The forward pass is done once; each product is one
    double-backward.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import IndependentNormal, ProbabilisticActor
        >>> net = torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=IndependentNormal,
        ...     return_log_prob=True)
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # as a collector
        ...     batch = actor(TensorDict({"observation": torch.randn(8, 3)}, [8]))
        >>> batch["advantage"] = torch.randn(8, 1)
        >>> fvp = make_fisher_vector_product(TRPOLoss(actor), batch, damping=0.1)
        >>> fvp(torch.ones(16)).shape
        torch.Size([16])
    """
    if damping < 0:
        raise ValueError(f"make_fisher_vector_product: damping must be >= 0, got {damping}.")
    params = _trainable_params(loss)
    with set_exploration_type(loss.deterministic_sampling_mode):
        fixed = loss._fixed_terms(batch)
        policy = loss._policy_terms(batch, fixed)
    fvp = _fvp_from_policy(loss, fixed, policy, params)
    numel = sum(p.numel() for p in params)

    def damped(vector: torch.Tensor) -> torch.Tensor:
        if vector.shape != (numel,):
            raise ValueError(
                f"fisher vector product: expected a vector of shape ({numel},), "
                f"got {tuple(vector.shape)}."
            )
        return fvp(vector) + damping * vector

    return damped


def trpo_step(
    loss: TRPOLoss,
    batch: TensorDictBase,
    *,
    max_kl: float = 0.01,
    damping: float = 0.1,
    cg_iters: int = 10,
    backtracks: int = 10,
    backtrack_ratio: float = 0.5,
    accept_ratio: float = 0.1,
    fisher_stride: int = 1,
) -> dict[str, float]:
    """One TRPO update of ``loss.actor_network``'s parameters, in place, on ``batch``.

    1. ``g``: gradient of the surrogate ``mean(ratio * advantage) (+ entropy_coeff * entropy)``;
    2. ``x``: conjugate-gradient solution of ``(F + damping I) x = g``, ``F`` the Fisher matrix
       (Hessian-vector products of the KL, see :func:`make_fisher_vector_product`);
    3. full step ``sqrt(2 max_kl / x^T F x) * x``;
    4. backtracking line search over fractions ``backtrack_ratio ** k``, ``k < backtracks``:
       a fraction is accepted when the exact mean KL from the pre-step policy is ``<= max_kl``,
       the surrogate improves, and the improvement is at least ``accept_ratio`` times the
       linear prediction ``g . step`` (as in Schulman's implementation). When none is accepted
       the parameters are restored exactly.

    ``fisher_stride`` > 1 computes the Fisher-vector products of step 2 on every
    ``fisher_stride``-th sample of the (flattened) batch, as OpenAI baselines' TRPO does with 5:
    the conjugate gradient's cost falls by that factor while the gradient, the step size and the
    line search's KL still use the whole batch.

    Only the actor's trainable parameters change; a value network is never touched, and no
    ``.grad`` is written.

    Returns:
        ``kl`` (of the applied step; 0 when rejected), ``surrogate_improvement``,
        ``expected_improvement`` (linear prediction for the applied fraction),
        ``step_fraction`` (0 when rejected), ``accepted`` (1.0 / 0.0), ``grad_norm``
        (of ``g``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> net = torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True)
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # as a collector
        ...     batch = actor(TensorDict({"observation": torch.randn(64, 3)}, [64]))
        >>> batch["advantage"] = -(batch["action"] ** 2).sum(-1, keepdim=True)
        >>> stats = trpo_step(TRPOLoss(actor), batch, max_kl=0.02)
        >>> stats["accepted"], stats["kl"] <= 0.02
        (1.0, True)
    """
    for name, value, ok, expected in (
        ("max_kl", max_kl, max_kl > 0, "> 0"),
        ("damping", damping, damping >= 0, ">= 0"),
        ("cg_iters", cg_iters, cg_iters >= 1, ">= 1"),
        ("backtracks", backtracks, backtracks >= 1, ">= 1"),
        ("backtrack_ratio", backtrack_ratio, 0 < backtrack_ratio < 1, "in (0, 1)"),
        ("accept_ratio", accept_ratio, accept_ratio >= 0, ">= 0"),
        ("fisher_stride", fisher_stride, fisher_stride >= 1, ">= 1"),
    ):
        if not ok:
            raise ValueError(f"trpo_step: {name} must be {expected}, got {value}.")
    params = _trainable_params(loss)
    rejected = {
        "kl": 0.0,
        "surrogate_improvement": 0.0,
        "expected_improvement": 0.0,
        "step_fraction": 0.0,
        "accepted": 0.0,
    }
    with set_exploration_type(loss.deterministic_sampling_mode):
        fixed = loss._fixed_terms(batch)
        policy = loss._policy_terms(batch, fixed)
        gain, entropy, _ = loss._terms(fixed, policy)
        surrogate = loss._surrogate(gain, entropy)
        surrogate0 = surrogate.item()
        if surrogate.requires_grad:
            grad = _flat_grad(surrogate, params, retain_graph=True).detach()
        else:
            grad = torch.zeros(sum(p.numel() for p in params), device=params[0].device)
        grad_norm = grad.norm().item()
        # the trust region is measured from the policy at the start of this step
        ref = _FixedTerms(
            batch_shape=fixed.batch_shape,
            advantage=fixed.advantage,
            old_log_prob=fixed.old_log_prob,
            old_loc=policy.loc.detach(),
            old_scale=policy.scale.detach(),
            action=fixed.action,
            mask=fixed.mask,
        )
        if grad_norm == 0.0 or not math.isfinite(grad_norm):
            return {**rejected, "grad_norm": grad_norm}
        if fisher_stride > 1:
            # the Fisher matrix estimated on a strided subsample of the batch
            sample = batch.reshape(-1)[::fisher_stride]
            fisher_fixed = loss._fixed_terms(sample)
            fisher_policy = loss._policy_terms(sample, fisher_fixed)
        else:
            fisher_fixed, fisher_policy = fixed, policy
        step_dir, quad = _natural_direction(
            loss, fisher_fixed, fisher_policy, params, grad, damping, cg_iters
        )
        del fisher_fixed, fisher_policy
        del policy, gain, entropy, surrogate  # free the graphs before the line search
        if not (quad > 0 and math.isfinite(quad)):
            return {**rejected, "grad_norm": grad_norm}
        full_step = math.sqrt(2.0 * max_kl / quad) * step_dir
        expected_rate = grad.dot(full_step).item()
        old_vector = parameters_to_vector(params).detach().clone()
        with torch.no_grad():
            for k in range(backtracks):
                fraction = backtrack_ratio**k
                _set_flat(params, old_vector + fraction * full_step)
                new_gain, new_entropy, kl = loss._terms(ref, loss._policy_terms(batch, ref))
                improvement = loss._surrogate(new_gain, new_entropy).item() - surrogate0
                kl = kl.item()
                expected = expected_rate * fraction
                if (
                    math.isfinite(kl)
                    and kl <= max_kl
                    and improvement > 0
                    and expected > 0
                    and improvement / expected >= accept_ratio
                ):
                    return {
                        "kl": kl,
                        "surrogate_improvement": improvement,
                        "expected_improvement": expected,
                        "step_fraction": fraction,
                        "accepted": 1.0,
                        "grad_norm": grad_norm,
                    }
            _set_flat(params, old_vector)
    return {**rejected, "grad_norm": grad_norm}

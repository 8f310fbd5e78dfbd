"""``LatentCode``: the InfoGAIL code c ~ p(c), drawn at reset and held through the episode."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import TensorDictPrimer
from torchrl.envs.transforms.utils import _get_reset

__all__ = ["LatentCode", "PRIORS"]

PRIORS = ("categorical", "uniform", "gaussian")


class LatentCode(TensorDictPrimer):
    """Writes the latent code ``c`` under ``out_key``: drawn at reset, carried unchanged by steps.

    Priors:
        - ``"categorical"``: a one-hot code over ``dim`` values, uniform or with ``probs``.
        - ``"uniform"``: continuous, each coordinate uniform on ``[low, high]``.
        - ``"gaussian"``: continuous, each coordinate standard normal.

    Partial resets (``"_reset"`` masks) redraw the code only where an episode restarts. Used out of
    an env (``latent(td)``, a replay-buffer transform) it draws one code per batch element.

    To evaluate a given behaviour, fix the code: ``latent.fix([0, 1, 0])``, a code between
    one-hots such as ``latent.fix([0.5, 0.5])``, or one code per env (``[*batch, dim]``); or use
    the context manager ``with latent.fixed(code): ...``. ``latent.unfix()`` restores sampling.

    Args:
        dim: number of code dimensions (number of modes for a categorical code).
        prior: one of ``"categorical"``, ``"uniform"``, ``"gaussian"``.
        probs: probabilities of the categorical values (default uniform).
        low, high: bounds of the uniform prior.
        out_key: where the code is written.
        seed: seed of the transform's own generator. ``None`` (default) seeds it from torch's
            global generator at the first draw, so ``torch.manual_seed`` makes runs reproducible
            and the workers of a seeded ``ParallelEnv`` (``penv.set_seed(s)`` seeds each
            worker's global generator differently) draw different codes.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from infogail_trl.envs import CirclesEnv
        >>> from infogail_trl.transforms import LatentCode
        >>> env = TransformedEnv(CirclesEnv(batch_size=4, horizon=8), LatentCode(3, seed=0))
        >>> codes = env.rollout(8)["latent"]
        >>> bool((codes == codes[:, :1]).all())  # held through each episode
        True
        >>> with env.transform.fixed([0.5, 0.5, 0.0]):
        ...     env.reset()["latent"][0].tolist()
        [0.5, 0.5, 0.0]
    """

    def __init__(
        self,
        dim: int,
        *,
        prior: str = "categorical",
        probs: Sequence[float] | torch.Tensor | None = None,
        low: float = -1.0,
        high: float = 1.0,
        out_key: NestedKey = "latent",
        seed: int | None = None,
        reset_key: NestedKey | None = None,
    ) -> None:
        if int(dim) < 1:
            raise ValueError(f"LatentCode: dim must be >= 1, got {dim}")
        if prior not in PRIORS:
            raise ValueError(f"LatentCode: unknown prior {prior!r}; expected one of {PRIORS}")
        dim = int(dim)
        if probs is not None:
            if prior != "categorical":
                raise ValueError(
                    f"LatentCode: probs only apply to the categorical prior, not {prior!r}"
                )
            probs = torch.as_tensor(probs, dtype=torch.float32)
            if (
                probs.shape != (dim,)
                or (probs < 0).any()
                or not torch.isclose(probs.sum(), torch.tensor(1.0))
            ):
                raise ValueError(
                    f"LatentCode: probs must be {dim} non-negative numbers summing to 1, "
                    f"got {probs.tolist()}"
                )
        else:
            probs = torch.full((dim,), 1.0 / dim)
        if prior == "uniform" and not low < high:
            raise ValueError(
                f"LatentCode: need low < high for the uniform prior, got {low}, {high}"
            )
        if prior == "categorical":
            spec = Bounded(0.0, 1.0, shape=(dim,), dtype=torch.float32)
        elif prior == "uniform":
            spec = Bounded(low, high, shape=(dim,), dtype=torch.float32)
        else:
            spec = Unbounded(shape=(dim,), dtype=torch.float32)
        self.dim = dim
        self.prior = prior
        self.low, self.high = float(low), float(high)
        self.out_key = out_key
        self._fixed: torch.Tensor | None = None
        self._generator: torch.Generator | None = None
        if seed is not None:
            self.manual_seed(seed)
        super().__init__(
            primers=Composite({out_key: spec}),
            default_value=self._draw_for_reset,
            single_default_value=True,
            expand_specs=True,
            reset_key=reset_key,
        )
        self.register_buffer("probs", probs)
        self._unbatched_primers = self.primers.clone()

    def _expand_shape(self, spec: Composite) -> Composite:
        # Expand from the unbatched spec, so the transform can move to an env of another size.
        return self._unbatched_primers.expand(
            (*self.parent.batch_size, *self._unbatched_primers.shape)
        )

    def reset_parent(self) -> None:
        """Detach from the env (e.g. to reuse the transform in a new env of any batch size)."""
        super().reset_parent()
        self.primers = self._unbatched_primers.clone()

    @property
    def discrete(self) -> bool:
        """Whether the code is one-hot (categorical prior)."""
        return self.prior == "categorical"

    def manual_seed(self, seed: int) -> LatentCode:
        """Reseed the code generator."""
        if self._generator is None:
            self._generator = torch.Generator()
        self._generator.manual_seed(int(seed))
        return self

    @property
    def generator(self) -> torch.Generator:
        """The code generator (seeded from torch's global generator on first use if unseeded)."""
        if self._generator is None:
            self.manual_seed(int(torch.randint(0, 2**62, ()).item()))
        return self._generator

    def sample(self, shape: Sequence[int] | torch.Size = ()) -> torch.Tensor:
        """Draw codes of shape ``[*shape, dim]`` from the prior (or the fixed code)."""
        shape = torch.Size(shape)
        if self._fixed is not None:
            fixed = self._fixed
            if fixed.ndim > 1:
                if fixed.shape[:-1] != shape[-(fixed.ndim - 1) :] and fixed.shape[:-1] != shape:
                    raise ValueError(
                        f"LatentCode: fixed codes of shape {tuple(fixed.shape)} do not fit a batch "
                        f"of shape {tuple(shape)}"
                    )
            return fixed.expand(*shape, self.dim).clone()
        n = shape.numel()
        if self.prior == "categorical":
            idx = torch.multinomial(self.probs, n, replacement=True, generator=self.generator)
            code = torch.nn.functional.one_hot(idx, self.dim).float()
        elif self.prior == "uniform":
            code = self.low + (self.high - self.low) * torch.rand(
                n, self.dim, generator=self.generator
            )
        else:
            code = torch.randn(n, self.dim, generator=self.generator)
        return code.reshape(*shape, self.dim).to(self.probs.device)

    def one_hot(self, index: int) -> torch.Tensor:
        """The one-hot code of ``index`` (categorical prior)."""
        if not self.discrete:
            raise ValueError(f"LatentCode.one_hot: the {self.prior!r} prior is not categorical")
        if not 0 <= index < self.dim:
            raise ValueError(
                f"LatentCode.one_hot: index must lie in [0, {self.dim - 1}], got {index}"
            )
        return torch.nn.functional.one_hot(torch.tensor(index), self.dim).float()

    def fix(self, code: Sequence[float] | torch.Tensor) -> LatentCode:
        """Use ``code`` (``[dim]`` or ``[*batch, dim]``) instead of sampling until :meth:`unfix`."""
        code = torch.as_tensor(code, dtype=torch.float32)
        if code.ndim == 0 or code.shape[-1] != self.dim:
            raise ValueError(
                f"LatentCode.fix: a code must end in dim {self.dim}, got shape {tuple(code.shape)}"
            )
        if not torch.isfinite(code).all():
            raise ValueError("LatentCode.fix: the code must be finite")
        spec = self.primers[self.out_key]
        if isinstance(spec, Bounded):
            low, high = spec.space.low.min().item(), spec.space.high.max().item()
            if (code < low).any() or (code > high).any():
                raise ValueError(
                    f"LatentCode.fix: code values must lie in [{low}, {high}] for the "
                    f"{self.prior!r} prior, got {code.tolist()}"
                )
        self._fixed = code.to(self.probs.device)
        return self

    def unfix(self) -> LatentCode:
        """Go back to drawing codes from the prior."""
        self._fixed = None
        return self

    @contextmanager
    def fixed(self, code: Sequence[float] | torch.Tensor) -> Iterator[LatentCode]:
        """Context manager: ``with latent.fixed(code):`` fixes the code, then restores the prior."""
        previous = self._fixed
        self.fix(code)
        try:
            yield self
        finally:
            self._fixed = previous

    def _draw_for_reset(self, reset: torch.Tensor | None = None) -> TensorDictBase:
        if reset is None:
            shape = self.parent.batch_size if self.parent is not None else torch.Size([])
            return TensorDict({self.out_key: self.sample(shape)}, batch_size=shape)
        if reset.all():
            return TensorDict({self.out_key: self.sample(reset.shape)}, batch_size=reset.shape)
        n = int(reset.sum())
        code = self.sample(reset.shape)[reset] if self._fixed is not None else self.sample((n,))
        return TensorDict({self.out_key: code}, batch_size=[n])

    def _reset_func(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # TensorDictPrimer's partial-reset path replaces the base env's reset output by a
        # zero-filled tensordict (the reset envs' observations and done flags are lost); here the
        # code is redrawn where "_reset" is set and the previous code kept elsewhere.
        parent = self.parent
        if (
            parent is not None
            and parent.batch_locked
            and self.primers.shape[: len(parent.shape)] != parent.batch_size
        ):
            self.primers = self._expand_shape(self.primers)
        reset = _get_reset(self.reset_key, tensordict)
        if not reset.any():
            return tensordict_reset
        drawn = self._draw_for_reset(reset).get(self.out_key)
        if reset.all():
            code = drawn
        else:
            previous = tensordict.get(self.out_key, None)
            if previous is None:
                previous = tensordict_reset.get(self.out_key, None)
            if previous is None:
                code = self.sample(reset.shape)
            else:
                code = previous.clone()
            code[reset] = drawn.to(code.device)
        device = tensordict_reset.device
        tensordict_reset.set(self.out_key, code if device is None else code.to(device))
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Draw one code per element of ``tensordict`` (the offline / replay-buffer path)."""
        tensordict.set(self.out_key, self.sample(tensordict.batch_size).to(tensordict.device))
        return tensordict

    def __repr__(self) -> str:
        fixed = None if self._fixed is None else self._fixed.tolist()
        return (
            f"{type(self).__name__}(dim={self.dim}, prior={self.prior!r}, "
            f"out_key={self.out_key!r}, fixed={fixed})"
        )

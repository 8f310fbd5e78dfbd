"""``LatentCode``: the InfoGAIL code c ~ p(c), drawn at reset and held through the episode.

Built on :class:`~torchrl.envs.transforms.Transform`'s documented extension points only:
``_reset`` (draw), ``_step`` (carry), ``_reset_on_native_autoreset`` (draw on an env's own
auto-reset), ``transform_observation_spec`` and ``transform_state_spec`` (the code is both an
observation and a state, like a ``TensorDictPrimer`` entry) and ``forward`` (the offline path).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["LatentCode", "PRIORS"]

PRIORS = ("categorical", "uniform", "gaussian")


class LatentCode(Transform):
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

    Devices: codes are always drawn on the CPU with the transform's own generator, then moved to
    the device of the data they are written into (the env's reset output, or the tensordict given
    to ``forward``), so a seed gives the same codes on every device and nothing caches a device.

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
        reset_key: the partial-reset key (default: the parent env's only reset key).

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
            probs = torch.as_tensor(probs, dtype=torch.float32).cpu()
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
        super().__init__(in_keys=[], out_keys=[out_key])
        self.dim = dim
        self.prior = prior
        self.low, self.high = float(low), float(high)
        self.out_key = out_key
        self._reset_key = reset_key
        self._fixed: torch.Tensor | None = None  # kept on the CPU, moved where it is written
        self._generator: torch.Generator | None = None
        if seed is not None:
            self.manual_seed(seed)
        # A buffer (it follows ``.to()``, and gives the default device of ``sample``); draws use
        # a CPU copy, as the generator is a CPU generator.
        self.register_buffer("probs", probs)

    # ------------------------------------------------------------------ the prior
    @property
    def discrete(self) -> bool:
        """Whether the code is one-hot (categorical prior)."""
        return self.prior == "categorical"

    @property
    def code_spec(self) -> TensorSpec:
        """The spec of one code (``[dim]``, on the CPU); the env's spec is this one, batched."""
        if self.prior == "categorical":
            return Bounded(0.0, 1.0, shape=(self.dim,), dtype=torch.float32)
        if self.prior == "uniform":
            return Bounded(self.low, self.high, shape=(self.dim,), dtype=torch.float32)
        return Unbounded(shape=(self.dim,), dtype=torch.float32)

    def manual_seed(self, seed: int) -> LatentCode:
        """Reseed the code generator."""
        if self._generator is None:
            self._generator = torch.Generator()
        self._generator.manual_seed(int(seed))
        return self

    @property
    def generator(self) -> torch.Generator:
        """The code generator, a CPU generator (seeded from torch's global one if unseeded)."""
        if self._generator is None:
            self.manual_seed(int(torch.randint(0, 2**62, ()).item()))
        return self._generator

    def sample(
        self, shape: Sequence[int] | torch.Size = (), *, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """Draw codes of shape ``[*shape, dim]`` from the prior (or the fixed code).

        The draw happens on the CPU; the codes are returned on ``device`` (default: the device of
        the transform's ``probs`` buffer).
        """
        shape = torch.Size(shape)
        device = self.probs.device if device is None else torch.device(device)
        if self._fixed is not None:
            fixed = self._fixed
            if fixed.ndim > 1:
                if fixed.shape[:-1] != shape[-(fixed.ndim - 1) :] and fixed.shape[:-1] != shape:
                    raise ValueError(
                        f"LatentCode: fixed codes of shape {tuple(fixed.shape)} do not fit a batch "
                        f"of shape {tuple(shape)}"
                    )
            return fixed.expand(*shape, self.dim).clone().to(device)
        n = shape.numel()
        if self.prior == "categorical":
            idx = torch.multinomial(self.probs.cpu(), n, replacement=True, generator=self.generator)
            code = torch.nn.functional.one_hot(idx, self.dim).float()
        elif self.prior == "uniform":
            code = self.low + (self.high - self.low) * torch.rand(
                n, self.dim, generator=self.generator
            )
        else:
            code = torch.randn(n, self.dim, generator=self.generator)
        return code.reshape(*shape, self.dim).to(device)

    def one_hot(self, index: int) -> torch.Tensor:
        """The one-hot code of ``index`` (categorical prior)."""
        if not self.discrete:
            raise ValueError(f"LatentCode.one_hot: the {self.prior!r} prior is not categorical")
        if not 0 <= index < self.dim:
            raise ValueError(
                f"LatentCode.one_hot: index must lie in [0, {self.dim - 1}], got {index}"
            )
        return torch.nn.functional.one_hot(torch.tensor(index), self.dim).float()

    # ------------------------------------------------------------------ fixing the code
    def fix(self, code: Sequence[float] | torch.Tensor) -> LatentCode:
        """Use ``code`` (``[dim]`` or ``[*batch, dim]``) instead of sampling until :meth:`unfix`."""
        code = torch.as_tensor(code, dtype=torch.float32).detach().cpu()
        if code.ndim == 0 or code.shape[-1] != self.dim:
            raise ValueError(
                f"LatentCode.fix: a code must end in dim {self.dim}, got shape {tuple(code.shape)}"
            )
        if not torch.isfinite(code).all():
            raise ValueError("LatentCode.fix: the code must be finite")
        spec = self.code_spec
        if isinstance(spec, Bounded):
            low, high = spec.space.low.min().item(), spec.space.high.max().item()
            if (code < low).any() or (code > high).any():
                raise ValueError(
                    f"LatentCode.fix: code values must lie in [{low}, {high}] for the "
                    f"{self.prior!r} prior, got {code.tolist()}"
                )
        self._fixed = code.clone()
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

    # ------------------------------------------------------------------ in an env
    @property
    def reset_key(self) -> NestedKey:
        """The partial-reset key read at reset (default: the parent env's only reset key)."""
        if self._reset_key is not None:
            return self._reset_key
        parent = self.parent
        if parent is None:
            return "_reset"
        keys = parent.reset_keys
        if len(keys) != 1:
            raise RuntimeError(
                f"LatentCode: the env has reset keys {keys}; pass reset_key= to say which one "
                "marks the episodes whose code is redrawn"
            )
        return keys[0]

    def _add_code_spec(self, spec: Composite | None, shape: torch.Size) -> Composite:
        if spec is None:
            spec = Composite(shape=shape)
        code = self.code_spec.expand(*spec.shape, self.dim)
        spec[self.out_key] = code if spec.device is None else code.to(spec.device)
        return spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return self._add_code_spec(observation_spec, observation_spec.shape)

    def transform_state_spec(self, state_spec: Composite | None) -> Composite:
        # The code is a state: step() reads it from the input to carry it into "next".
        shape = self.parent.batch_size if self.parent is not None else torch.Size([])
        return self._add_code_spec(state_spec, shape)

    def _reset_mask(self, tensordict: TensorDictBase | None, batch_size: torch.Size):
        """``[*batch]`` bool: the envs that restart (all of them without a reset key)."""
        reset = None if tensordict is None else tensordict.get(self.reset_key, None)
        if reset is None:
            return torch.ones(batch_size, dtype=torch.bool)
        if reset.ndim > len(batch_size):
            reset = reset.flatten(len(batch_size), -1).any(-1)
        return reset.cpu()

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # The code is redrawn where "_reset" is set and kept elsewhere (partial resets).
        reset = self._reset_mask(tensordict, tensordict_reset.batch_size)
        previous = None if tensordict is None else tensordict.get(self.out_key, None)
        if previous is None:
            previous = tensordict_reset.get(self.out_key, None)
        device = tensordict_reset.device
        if device is None and previous is not None:
            device = previous.device
        if device is None and self.parent is not None:
            device = self.parent.device
        if not reset.any():
            if previous is not None:
                tensordict_reset.set(self.out_key, previous.to(device))
            return tensordict_reset
        if reset.all():
            code = self.sample(reset.shape, device="cpu")
        else:
            if self._fixed is not None:
                drawn = self.sample(reset.shape, device="cpu")[reset]
            else:
                drawn = self.sample((int(reset.sum()),), device="cpu")
            code = previous.cpu().clone() if previous is not None else self.sample(reset.shape)
            code[reset] = drawn.to(code.device)
        tensordict_reset.set(self.out_key, code.to(device))
        return tensordict_reset

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._reset(tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # Carry the code into "next", unless a later part of the pipeline already wrote one.
        if self.out_key not in next_tensordict.keys(True):
            code = tensordict.get(self.out_key, None)
            if code is None:
                raise KeyError(
                    f"LatentCode: the step input lacks the code {self.out_key!r} (reset the env "
                    "first, or pass the tensordict that reset() returned)"
                )
            next_tensordict.set(self.out_key, code)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Draw one code per element of ``tensordict`` (the offline / replay-buffer path)."""
        device = tensordict.device if tensordict.device is not None else self.probs.device
        tensordict.set(self.out_key, self.sample(tensordict.batch_size, device=device))
        return tensordict

    def __repr__(self) -> str:
        fixed = None if self._fixed is None else self._fixed.tolist()
        return (
            f"{type(self).__name__}(dim={self.dim}, prior={self.prior!r}, "
            f"out_key={self.out_key!r}, fixed={fixed})"
        )

"""A frozen torchvision ResNet trunk as a TorchRL transform: pixels in, image features out.

The paper (section 3.3, appendix) feeds the policy the activations of an ImageNet ResNet-50 cut
at an inner block (a 110x200 crop gives a 7x13x1024 map). :class:`ResNetFeatures` computes such
features inside a :class:`~torchrl.envs.TransformedEnv`, on a replay-buffer sample, or once on a
whole dataset of demonstrations (:meth:`ResNetFeatures.featurize`).
"""

from __future__ import annotations

import itertools
import os
import shlex
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase, unravel_key
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.tensor_specs import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "ResNetFeatures", "ResNetWeightsError"]

#: ImageNet channel statistics (RGB, for inputs scaled to [0, 1]), as torchvision's presets use.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_ARCHS = ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152")
_LAYERS = ("layer1", "layer2", "layer3", "layer4", "avgpool")
_STEM = ("conv1", "bn1", "relu", "maxpool")
_LAYOUTS = ("auto", "chw", "hwc")
_CHECK_RANGE = ("first", "always", "never")


class ResNetWeightsError(RuntimeError):
    """The weights asked of :class:`ResNetFeatures` could not be obtained or did not fit."""


def _tv_builder(arch: str) -> tuple[Callable[..., nn.Module], Any]:
    """The torchvision constructor and weights enum of ``arch``."""
    from torchvision import models

    weights_enum = getattr(models, f"ResNet{arch[len('resnet') :]}_Weights")
    return getattr(models, arch), weights_enum


def _offline_help(arch: str, weights: Any, err: BaseException) -> str:
    """What to do without internet; each command sits alone on a line and runs when pasted."""
    filename = weights.url.rsplit("/", 1)[-1]
    checkpoints = Path(torch.hub.get_dir()) / "checkpoints"
    download = f'import torchvision; torchvision.models.{arch}(weights="{weights.name}")'
    save = (
        f"import torch, torchvision; torch.save(torchvision.models.{arch}("
        f'weights="{weights.name}").state_dict(), "state_dict.pt")'
    )
    return (
        f"ResNetFeatures: could not obtain torchvision's ImageNet weights {weights} for "
        f"'{arch}' ({type(err).__name__}: {err}). This machine may have no internet access. "
        "To supply the weights, do one of:\n"
        "  1. on a machine with internet, run\n"
        f"       python -c {shlex.quote(download)}\n"
        f"     then copy the cached file '{filename}' (in that machine's "
        "$TORCH_HOME/hub/checkpoints/, ~/.cache/torch/hub/checkpoints/ by default) to this "
        f"machine's '{checkpoints / filename}' ($TORCH_HOME/hub/checkpoints/{filename}), e.g. "
        "from the folder holding it:\n"
        f"       mkdir -p {shlex.quote(str(checkpoints))}\n"
        f"       cp {shlex.quote(filename)} {shlex.quote(str(checkpoints))}/\n"
        "  2. or write a state-dict file (on a machine with internet) with\n"
        f"       python -c {shlex.quote(save)}\n"
        f"     and pass weights=/path/to/state_dict.pt (a state dict of torchvision's {arch});\n"
        "  3. or pass weights=None for a randomly initialised trunk."
    )


def _describe(keys: Sequence[str], limit: int = 8) -> str:
    keys = list(keys)
    shown = ", ".join(repr(k) for k in keys[:limit])
    return f"[{shown}{', ...' if len(keys) > limit else ''}] ({len(keys)} keys)"


def _load_state_dict_file(path: Path, model: nn.Module, kept: Sequence[str], arch: str) -> None:
    """Loads the entries of ``kept`` top-level modules of ``model`` from a state-dict file."""
    if not path.is_file():
        raise FileNotFoundError(
            f"ResNetFeatures: weights file '{path}' does not exist (expected a file written by "
            f"torch.save(torchvision.models.{arch}(...).state_dict()), 'imagenet' or None)"
        )
    try:
        state_dict = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # corrupt, truncated or not a torch file
        raise ResNetWeightsError(
            f"ResNetFeatures: could not read weights file '{path}' ({type(err).__name__}: {err}); "
            f"expected a state dict written by torch.save(torchvision.models.{arch}(...)"
            ".state_dict())"
        ) from err
    if not isinstance(state_dict, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state_dict.items()
    ):
        raise ResNetWeightsError(
            f"ResNetFeatures: weights file '{path}' holds a {type(state_dict).__name__}, not a "
            "state dict (a mapping of parameter names to tensors, as written by "
            f"torch.save(torchvision.models.{arch}(...).state_dict()))"
        )
    expected = model.state_dict()
    needed = [k for k in expected if k.split(".", 1)[0] in kept]
    unexpected = [k for k in state_dict if k not in expected]
    missing = [k for k in needed if k not in state_dict and not k.endswith("num_batches_tracked")]
    mismatched = [
        f"{k}: file {tuple(state_dict[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in needed
        if k in state_dict and state_dict[k].shape != expected[k].shape
    ]
    if unexpected or missing or mismatched:
        problems = []
        if unexpected:
            problems.append(f"unexpected keys {_describe(unexpected)}")
        if missing:
            problems.append(f"missing keys {_describe(missing)}")
        if mismatched:
            problems.append(f"shape mismatches {_describe(mismatched)}")
        hint = ""
        prefixes = {k.split(".", 1)[0] for k in unexpected}
        if prefixes and prefixes <= {"module", "trunk", "model"}:
            hint = f" (keys carry a {sorted(prefixes)} prefix: strip it before saving)"
        raise ResNetWeightsError(
            f"ResNetFeatures: weights file '{path}' does not match torchvision's {arch} trunk up "
            f"to '{kept[-1]}': {'; '.join(problems)}{hint}"
        )
    model.load_state_dict({k: state_dict[k] for k in needed if k in state_dict}, strict=False)


def _build_trunk(
    arch: str, layer: str, weights: Any, *, seed: int | None = 0
) -> tuple[nn.Sequential, str]:
    """A torchvision ResNet cut after ``layer``; returns it and a description of its weights.

    A random initialisation draws from its own generator seeded with ``seed`` (the global RNG
    is left as it was), so every process builds the same trunk; ``seed=None`` draws from the
    global RNG.
    """
    builder, weights_enum = _tv_builder(arch)
    kept = [*_STEM, *_LAYERS[: _LAYERS.index(layer) + 1]]
    if weights is None:
        if seed is None:
            model = builder(weights=None)
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(seed))
                model = builder(weights=None)
        source = "random" if seed is None else f"random(seed={int(seed)})"
    elif isinstance(weights, weights_enum) or (
        isinstance(weights, str) and (weights == "imagenet" or weights in weights_enum.__members__)
    ):
        if isinstance(weights, str):
            weights = weights_enum.IMAGENET1K_V1 if weights == "imagenet" else weights_enum[weights]
        try:
            model = builder(weights=weights)
        except (OSError, RuntimeError) as err:  # URLError is an OSError; hash failures too
            raise ResNetWeightsError(_offline_help(arch, weights, err)) from err
        source = str(weights)
    elif isinstance(weights, (str, os.PathLike)):
        path = Path(weights).expanduser()
        model = builder(weights=None)
        _load_state_dict_file(path, model, kept, arch)
        source = str(path)
    else:
        raise TypeError(
            "ResNetFeatures: weights must be 'imagenet', a torchvision weights name or enum "
            f"member of {weights_enum.__name__}, a path to a state-dict file, or None; got "
            f"{type(weights).__name__} {weights!r}"
        )
    modules = OrderedDict((name, getattr(model, name)) for name in kept)
    if layer == "avgpool":
        modules["flatten"] = nn.Flatten(1)
    return nn.Sequential(modules), source


class ResNetFeatures(Transform):
    """Features of a frozen torchvision ResNet trunk cut after a named layer.

    Frames (uint8 in [0, 255], or float in [0, 1]) are optionally cropped and resized
    (bilinear, antialiased), normalised with the ImageNet mean and std, and passed through a
    ResNet whose layers after ``layer`` are dropped. The trunk is frozen: ``eval`` mode (also
    after ``.train()``: BatchNorm statistics never change), ``requires_grad=False``, run under
    ``torch.no_grad()``. Frames are processed ``batch_size`` at a time on the trunk's device;
    the features come back on the input's device as float tensors
    ``[*leading_dims, *feature_shape]``.

    Args:
        in_keys: pixel entries to read. Defaults to ``["pixels"]``.
        out_keys: feature entries to write, one per in_key. Defaults to ``["features"]``.

    Keyword Args:
        arch: ``"resnet18"``, ``"resnet34"``, ``"resnet50"``, ``"resnet101"`` or ``"resnet152"``.
        layer: cut after ``"layer1"`` ... ``"layer4"`` (a ``[C, h, w]`` map) or ``"avgpool"``
            (a ``[C]`` vector). ResNet-50 ``"layer3"`` on a 110x200 frame gives ``[1024, 7, 13]``.
        weights: ``"imagenet"`` (torchvision's ``IMAGENET1K_V1``, downloaded and cached by
            torchvision; ``"IMAGENET1K_V2"``, ``"DEFAULT"`` or an enum member also work), a path
            to a state-dict file (``torch.save(model.state_dict())`` of a torchvision ResNet, or
            only the trunk's entries), or ``None`` for random initialisation. Weights that
            cannot be had raise :class:`ResNetWeightsError`, which says how to supply them.
        resize: ``(H, W)`` the frames are resized to after cropping; ``None`` keeps the size.
        crop: ``(top, left, height, width)`` window cut from each frame before resizing (as
            ``torchvision.transforms.functional.crop``); ``None`` keeps the whole frame.
        flatten: flatten each feature map to a vector.
        pixel_layout: ``"chw"`` (``[..., 3, H, W]``), ``"hwc"`` (``[..., H, W, 3]``) or
            ``"auto"`` (whichever of dim -3 or dim -1 has 3 entries). With ``grayscale_stack``
            it places the stack dim: ``[..., k, H, W]`` (``"chw"``/``"auto"``) or
            ``[..., H, W, k]`` (``"hwc"``).
        grayscale_stack: frames are ``k`` stacked grayscale images (as highway-env's
            ``GrayscaleObservation`` gives); each is replicated to 3 channels and featurised,
            and the ``k`` feature maps are concatenated along channels (``[k * C, h, w]``).
            The last two dims are taken as (H, W) as they come: highway-env's frames are
            ``(k, W, H)`` (its ``observation_shape`` is ``(W, H)``), so transpose them first if
            the trunk should see upright images.
        batch_size: most images passed through the trunk at once.
        device: device of the trunk (``.to(device)`` moves it later). Defaults to CPU.
        del_keys: remove the in_keys (the pixels) from the data and the spec.
        check_range: when float frames are checked to lie in ``[0, 1]`` (a check reads the
            values back to the host: a sync when they are on a GPU). ``"first"`` (default):
            in an environment only the first float frames of each in_key are checked, so env
            steps run without host syncs; direct calls (``t(td)``, a replay-buffer sample,
            :meth:`featurize`) check every batch. ``"always"``: every call checks.
            ``"never"``: no check.
        seed: with ``weights=None``, the seed of the random initialisation (the same trunk in
            every process, e.g. collector workers and the expert's cached features); ``None``
            draws from torch's global RNG.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.transforms.resnet_features import ResNetFeatures
        >>> t = ResNetFeatures(arch="resnet18", layer="layer3", weights=None)
        >>> td = TensorDict(pixels=torch.randint(0, 256, (2, 5, 64, 96, 3), dtype=torch.uint8),
        ...                 batch_size=[2, 5])
        >>> t(td)["features"].shape
        torch.Size([2, 5, 256, 4, 6])
        >>> t.feature_shape((3, 110, 200))
        torch.Size([256, 7, 13])

        In an environment (the spec is computed from shapes alone, on the ``meta`` device):

        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = TransformedEnv(base_env, ResNetFeatures(weights="imagenet"))  # doctest: +SKIP
        >>> check_env_specs(env)  # doctest: +SKIP

        Featurise a dataset once (the features are cached, not recomputed every epoch):

        >>> demos = TensorDict(pixels=torch.randint(0, 256, (4, 8, 3, 64, 64), dtype=torch.uint8),
        ...                    batch_size=[4, 8])
        >>> demos = t.featurize(demos, batch_size=16)
        >>> demos["features"].shape
        torch.Size([4, 8, 256, 4, 4])
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | NestedKey | None = None,
        out_keys: Sequence[NestedKey] | NestedKey | None = None,
        *,
        arch: str = "resnet50",
        layer: str = "layer3",
        weights: str | os.PathLike | None = "imagenet",
        resize: tuple[int, int] | None = None,
        crop: tuple[int, int, int, int] | None = None,
        flatten: bool = False,
        pixel_layout: str = "auto",
        grayscale_stack: bool = False,
        batch_size: int = 256,
        device: torch.device | str | None = None,
        del_keys: bool = False,
        check_range: str = "first",
        seed: int | None = 0,
    ) -> None:
        if arch not in _ARCHS:
            raise ValueError(f"ResNetFeatures: unknown arch {arch!r}; valid choices: {_ARCHS}")
        if layer not in _LAYERS:
            raise ValueError(f"ResNetFeatures: unknown layer {layer!r}; valid choices: {_LAYERS}")
        if pixel_layout not in _LAYOUTS:
            raise ValueError(
                f"ResNetFeatures: unknown pixel_layout {pixel_layout!r}; valid choices: {_LAYOUTS}"
            )
        if check_range not in _CHECK_RANGE:
            raise ValueError(
                f"ResNetFeatures: unknown check_range {check_range!r}; valid choices: "
                f"{_CHECK_RANGE}"
            )
        if resize is not None:
            if len(resize) != 2 or any(int(s) != s or s < 1 for s in resize):
                raise ValueError(f"ResNetFeatures: resize must be (H, W) > 0, got {resize!r}")
            resize = (int(resize[0]), int(resize[1]))
        if crop is not None:
            if len(crop) != 4 or any(int(c) != c for c in crop) or min(crop) < 0:
                raise ValueError(
                    f"ResNetFeatures: crop must be (top, left, height, width) of non-negative "
                    f"ints, got {crop!r}"
                )
            if crop[2] < 1 or crop[3] < 1:
                raise ValueError(f"ResNetFeatures: crop height and width must be >= 1: {crop!r}")
            crop = tuple(int(c) for c in crop)
        _check_batch_size(batch_size)
        if in_keys is None:
            in_keys = ["pixels"]
        if out_keys is None:
            out_keys = ["features"]
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        if len(self.in_keys) != len(self.out_keys):
            raise ValueError(
                f"ResNetFeatures: in_keys {self.in_keys} and out_keys {self.out_keys} must have "
                "the same length"
            )
        self.arch = arch
        self.layer = layer
        self.resize = resize
        self.crop = crop
        self.flatten = bool(flatten)
        self.pixel_layout = pixel_layout
        self.grayscale_stack = bool(grayscale_stack)
        self.batch_size = int(batch_size)
        self.del_keys = bool(del_keys)
        self.check_range = check_range
        # in_keys whose float frames passed the range check in an env ("first")
        self._range_checked: set[NestedKey] = set()
        trunk, self.weights_source = _build_trunk(arch, layer, weights, seed=seed)
        trunk.requires_grad_(False)
        self.trunk = trunk.eval()
        self.register_buffer("loc", torch.tensor(IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(IMAGENET_STD).view(3, 1, 1), persistent=False)
        if device is not None:
            self.to(device)

    # -- module state -------------------------------------------------------------------------
    def train(self, mode: bool = True) -> ResNetFeatures:
        """Sets the transform's mode; the trunk stays in ``eval`` mode (BatchNorm frozen)."""
        super().train(mode)
        self.trunk.eval()
        return self

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(arch={self.arch}, layer={self.layer}, "
            f"weights={self.weights_source}, resize={self.resize}, crop={self.crop}, "
            f"in_keys={self.in_keys}, out_keys={self.out_keys})"
        )

    # -- tensors ------------------------------------------------------------------------------
    def _channels_first(self, pixels: torch.Tensor, key: NestedKey) -> torch.Tensor:
        """``pixels`` as ``[..., c, H, W]`` (c = 3, or k with ``grayscale_stack``)."""
        if pixels.dtype != torch.uint8 and not pixels.is_floating_point():
            raise TypeError(
                f"ResNetFeatures: entry {key!r} has dtype {pixels.dtype}; expected uint8 in "
                "[0, 255] or a float in [0, 1]"
            )
        if pixels.ndim < 3:
            raise ValueError(
                f"ResNetFeatures: entry {key!r} has shape {tuple(pixels.shape)}; expected at "
                "least 3 dims ([..., 3, H, W], [..., H, W, 3] or a [..., k, H, W] grayscale stack)"
            )
        shape = tuple(pixels.shape)
        if self.grayscale_stack:
            return pixels.movedim(-1, -3) if self.pixel_layout == "hwc" else pixels
        layout = self.pixel_layout
        if layout == "auto":
            if shape[-3] == 3 and shape[-1] == 3:
                raise ValueError(
                    f"ResNetFeatures: entry {key!r} has shape {shape}: both dim -3 and dim -1 "
                    "have 3 entries, so the layout is ambiguous; pass pixel_layout='chw' or 'hwc'"
                )
            layout = "chw" if shape[-3] == 3 else "hwc" if shape[-1] == 3 else None
            if layout is None:
                raise ValueError(
                    f"ResNetFeatures: entry {key!r} has shape {shape}; expected RGB frames "
                    "[..., 3, H, W] or [..., H, W, 3] (for stacked grayscale frames "
                    "[..., k, H, W] pass grayscale_stack=True)"
                )
        channel_dim = -3 if layout == "chw" else -1
        if shape[channel_dim] != 3:
            raise ValueError(
                f"ResNetFeatures: entry {key!r} has shape {shape}; pixel_layout={layout!r} "
                f"expects 3 channels at dim {channel_dim}"
            )
        return pixels if layout == "chw" else pixels.movedim(-1, -3)

    def _check_range(self, pixels: torch.Tensor, key: NestedKey) -> None:
        """Float frames must lie in [0, 1]: reads two numbers back (a host sync on a GPU)."""
        if pixels.numel() and not pixels.is_meta:
            low, high = torch.stack(torch.aminmax(pixels)).tolist()
            if low < -1e-4 or high > 1.0 + 1e-4:  # tolerate rounding from resizing
                raise ValueError(
                    f"ResNetFeatures: float entry {key!r} has values in [{low:.4g}, {high:.4g}]; "
                    "expected [0, 1] (or pass uint8 in [0, 255])"
                )

    def _preprocess(self, frames: torch.Tensor, key: NestedKey) -> torch.Tensor:
        """``[n, c, H, W]`` raw frames -> normalised float ``[n, c, h, w]`` on the trunk.

        Meta frames stay on the meta device (shapes only, nothing computed).
        """
        weight = self.trunk.conv1.weight  # the trunk's device and dtype, wherever it was moved
        device = frames.device if frames.is_meta else weight.device
        if frames.dtype == torch.uint8:
            frames = frames.to(device).to(weight.dtype).div_(255.0)
        else:
            frames = frames.to(device, weight.dtype)
        if self.crop is not None:
            top, left, height, width = self.crop
            if top + height > frames.shape[-2] or left + width > frames.shape[-1]:
                raise ValueError(
                    f"ResNetFeatures: crop (top, left, height, width)={self.crop} does not fit "
                    f"in the {frames.shape[-2]}x{frames.shape[-1]} frames of entry {key!r}"
                )
            frames = frames[..., top : top + height, left : left + width]
        if self.resize is not None and tuple(frames.shape[-2:]) != self.resize:
            frames = F.interpolate(
                frames, size=self.resize, mode="bilinear", align_corners=False, antialias=True
            )
        if self.grayscale_stack:
            frames = frames.expand(-1, 3, -1, -1)
        # contiguous: the same features whatever the input's memory layout (HWC or CHW)
        loc, scale = self.loc.to(frames), self.scale.to(frames)
        return ((frames - loc) / scale).contiguous()

    def _run_trunk(self, x: torch.Tensor) -> torch.Tensor:
        if not x.is_meta:
            return self.trunk(x)
        # shapes only: the trunk's forward on meta copies of its parameters (no data copied)
        state = {
            name: tensor.to("meta")
            for name, tensor in itertools.chain(
                self.trunk.named_parameters(), self.trunk.named_buffers()
            )
        }
        return torch.func.functional_call(self.trunk, state, (x,))

    def _featurize_chunk(self, chunk: torch.Tensor, key: NestedKey) -> torch.Tensor:
        """``[n, c, H, W]`` -> ``[n, *feature_shape]`` on the trunk's device."""
        n, c = chunk.shape[:2]
        if self.grayscale_stack:
            chunk = chunk.reshape(n * c, 1, *chunk.shape[-2:])
        with torch.no_grad():
            out = self._run_trunk(self._preprocess(chunk, key))
        if self.grayscale_stack:  # k maps of C channels -> k * C channels
            out = out.reshape(n, c * out.shape[1], *out.shape[2:])
        if self.flatten:
            out = out.flatten(1)
        return out

    def _featurize_tensor(
        self,
        pixels: torch.Tensor,
        key: NestedKey = "pixels",
        *,
        batch_size: int | None = None,
        check_range: bool = True,
    ) -> torch.Tensor:
        batch_size = self.batch_size if batch_size is None else batch_size
        frames = self._channels_first(pixels, key)
        if check_range and frames.is_floating_point():
            self._check_range(frames, key)
        leading = frames.shape[:-3]
        frames = frames.reshape(-1, *frames.shape[-3:])
        per_chunk = max(1, batch_size // frames.shape[1]) if self.grayscale_stack else batch_size
        out = None
        for start in range(0, max(frames.shape[0], 1), per_chunk):
            features = self._featurize_chunk(frames[start : start + per_chunk], key)
            if out is None:
                if features.shape[0] == frames.shape[0]:  # a single chunk
                    return features.to(pixels.device).reshape(*leading, *features.shape[1:])
                out = torch.empty(
                    (frames.shape[0], *features.shape[1:]),
                    dtype=features.dtype,
                    device=pixels.device,
                )
            out[start : start + features.shape[0]] = features
        return out.reshape(*leading, *out.shape[1:])

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return self._featurize_tensor(obs)

    def feature_shape(
        self, pixel_shape: Sequence[int], *, dtype: torch.dtype = torch.uint8
    ) -> torch.Size:
        """The shape of the features of one frame (or stack) of ``pixel_shape``.

        Exact and cheap: the trunk runs on a ``meta`` tensor (shapes only, no computation).

        Example:
            >>> ResNetFeatures(arch="resnet50", weights=None).feature_shape((110, 200, 3))
            torch.Size([1024, 7, 13])
        """
        return self._features_meta(pixel_shape, dtype=dtype).shape[1:]

    def _features_meta(
        self, pixel_shape: Sequence[int], *, dtype: torch.dtype, key: NestedKey = "pixels"
    ) -> torch.Tensor:
        """The features of one frame of ``pixel_shape``, as a ``[1, ...]`` meta tensor."""
        frames = torch.empty((1, *pixel_shape), dtype=dtype, device="meta")
        return self._featurize_tensor(frames, key)

    # -- tensordicts ----------------------------------------------------------------------------
    def _transform_td(
        self,
        tensordict: TensorDictBase,
        *,
        batch_size: int | None = None,
        env_step: bool = False,
    ) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            pixels = tensordict.get(in_key, None)
            if pixels is None:
                if self.missing_tolerance:
                    continue
                raise KeyError(
                    f"ResNetFeatures: entry {in_key!r} not found in the tensordict (keys: "
                    f"{sorted(map(str, tensordict.keys(True, True)))})"
                )
            check = self.check_range == "always" or (
                self.check_range == "first"
                and (not env_step or unravel_key(in_key) not in self._range_checked)
            )
            features = self._featurize_tensor(
                pixels, in_key, batch_size=batch_size, check_range=check
            )
            if check and env_step and pixels.is_floating_point():
                self._range_checked.add(unravel_key(in_key))
            tensordict.set(out_key, features)
        if self.del_keys:
            out_keys = {unravel_key(k) for k in self.out_keys}
            tensordict.exclude(*(k for k in self.in_keys if k not in out_keys), inplace=True)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._transform_td(next_tensordict, env_step=True)

    @dispatch(source="in_keys", dest="out_keys", auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the features of the in_keys of ``tensordict`` (a replay-buffer sample, a batch).

        Example:
            >>> from tensordict import TensorDict
            >>> t = ResNetFeatures(arch="resnet18", layer="avgpool", weights=None)
            >>> t(TensorDict(pixels=torch.zeros(4, 3, 32, 32, dtype=torch.uint8),
            ...              batch_size=[4]))["features"].shape
            torch.Size([4, 512])
        """
        return self._transform_td(tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            tensordict_reset = self._transform_td(tensordict_reset, env_step=True)
        return tensordict_reset

    def featurize(
        self,
        data: TensorDictBase,
        *,
        batch_size: int | None = None,
        include_next: bool = True,
    ) -> TensorDictBase:
        """Featurises a whole dataset once, writing the out_keys in place, and returns it.

        Frames go through the trunk ``batch_size`` at a time (default: the transform's
        ``batch_size``), so the dataset only has to fit in memory as pixels plus features.
        With ``include_next``, ``("next", in_key)`` entries, when present, get
        ``("next", out_key)`` features as in an environment rollout. With ``del_keys`` the
        pixels are removed afterwards.

        Example:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> t = ResNetFeatures(arch="resnet18", layer="layer2", weights=None, del_keys=True)
            >>> pixels = torch.randint(0, 256, (3, 10, 64, 64, 3), dtype=torch.uint8)
            >>> nxt = TensorDict(pixels=pixels, batch_size=[3, 10])
            >>> demos = TensorDict(pixels=pixels, next=nxt, batch_size=[3, 10])
            >>> demos = t.featurize(demos, batch_size=8)
            >>> demos["features"].shape, demos["next", "features"].shape, "pixels" in demos
            (torch.Size([3, 10, 128, 8, 8]), torch.Size([3, 10, 128, 8, 8]), False)
        """
        if not isinstance(data, TensorDictBase):
            raise TypeError(
                f"ResNetFeatures.featurize: expected a TensorDictBase, got {type(data).__name__}"
            )
        batch_size = self.batch_size if batch_size is None else batch_size
        _check_batch_size(batch_size)
        self._transform_td(data, batch_size=batch_size)
        if include_next and isinstance(data.get("next", None), TensorDictBase):
            with _set_missing_tolerance(self, True):
                self._transform_td(data.get("next"), batch_size=batch_size)
        return data

    # -- specs --------------------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if not isinstance(observation_spec, Composite):
            raise TypeError(
                "ResNetFeatures: expected a Composite observation spec, got "
                f"{type(observation_spec).__name__}"
            )
        keys = set(observation_spec.keys(True, True))
        batch_dims = observation_spec.shape
        observation_spec = observation_spec.clone()
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if in_key not in keys:
                raise KeyError(
                    f"ResNetFeatures: entry {in_key!r} not found in the observation spec (keys: "
                    f"{sorted(map(str, keys))})"
                )
            spec = observation_spec[in_key]
            if tuple(spec.shape[: len(batch_dims)]) != tuple(batch_dims):
                raise ValueError(
                    f"ResNetFeatures: spec of {in_key!r} has shape {tuple(spec.shape)}, which "
                    f"does not start with the env batch dims {tuple(batch_dims)}"
                )
            features = self._features_meta(
                spec.shape[len(batch_dims) :], dtype=spec.dtype, key=in_key
            )
            observation_spec[out_key] = Unbounded(
                shape=(*batch_dims, *features.shape[1:]), dtype=features.dtype, device=spec.device
            )
        if self.del_keys:
            out_keys = {unravel_key(k) for k in self.out_keys}
            for in_key in self.in_keys:
                if in_key not in out_keys:
                    del observation_spec[in_key]
        return observation_spec


def _check_batch_size(batch_size: int) -> None:
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"ResNetFeatures: batch_size must be a positive int, got {batch_size!r}")

"""Tests of ResNetFeatures: shapes, layouts, normalisation, weights, specs, datasets."""

from __future__ import annotations

import functools
import shlex
import subprocess
import urllib.error

import pytest
import torch
import torchvision
import torchvision.transforms.functional as TF
from tensordict import TensorDict, TensorDictBase
from torchrl.data import (
    Bounded,
    Categorical,
    Composite,
    LazyTensorStorage,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from infogail_trl.transforms.resnet_features import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    ResNetFeatures,
    ResNetWeightsError,
)


def _frames(*shape: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)


def _seeded_resnet(arch: str = "resnet18", seed: int = 0) -> torch.nn.Module:
    """A torchvision ResNet with random but non-trivial BatchNorm statistics, in eval mode."""
    torch.manual_seed(seed)
    model = getattr(torchvision.models, arch)(weights=None)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.1, 0.1)
    return model.eval()


def _manual_trunk(model: torch.nn.Module, x: torch.Tensor, layer: str) -> torch.Tensor:
    x = model.maxpool(model.relu(model.bn1(model.conv1(x))))
    for name in ("layer1", "layer2", "layer3", "layer4"):
        x = getattr(model, name)(x)
        if name == layer:
            return x
    return torch.flatten(model.avgpool(x), 1)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Small convolutions on a shared 2-core machine run far faster on one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def r18(_one_thread) -> ResNetFeatures:
    return ResNetFeatures(arch="resnet18", layer="layer2", weights=None)


@pytest.fixture(scope="module")
def seeded_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[torch.nn.Module, str]:
    model = _seeded_resnet("resnet18")
    path = tmp_path_factory.mktemp("weights") / "resnet18.pt"
    torch.save(model.state_dict(), path)
    return model, str(path)


# -- shapes -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("layer", "shape"),
    [
        ("layer1", (64, 16, 24)),
        ("layer2", (128, 8, 12)),
        ("layer3", (256, 4, 6)),
        ("layer4", (512, 2, 3)),
        ("avgpool", (512,)),
    ],
)
def test_resnet18_layer_shapes(layer: str, shape: tuple[int, ...]) -> None:
    t = ResNetFeatures(arch="resnet18", layer=layer, weights=None)
    out = t(TensorDict(pixels=_frames(2, 3, 3, 64, 96), batch_size=[2, 3]))["features"]
    assert out.shape == (2, 3, *shape)
    assert out.dtype == torch.float32
    assert t.feature_shape((3, 64, 96)) == shape
    flat = ResNetFeatures(arch="resnet18", layer=layer, weights=None, flatten=True)
    assert flat.feature_shape((64, 96, 3)) == (torch.Size(shape).numel(),)


def test_resnet50_layer3_on_authors_crop() -> None:
    t = ResNetFeatures(arch="resnet50", layer="layer3", weights=None)
    out = t(TensorDict(pixels=_frames(2, 110, 200, 3), batch_size=[2]))["features"]
    assert out.shape == (2, 1024, 7, 13)
    r34 = ResNetFeatures(arch="resnet34", layer="layer4", weights=None)
    assert r34.feature_shape((3, 110, 200)) == (512, 4, 7)


def test_resize_and_crop_change_the_trunk_input(r18: ResNetFeatures) -> None:
    resized = ResNetFeatures(arch="resnet18", layer="layer2", weights=None, resize=(64, 32))
    assert resized.feature_shape((3, 110, 200)) == (128, 8, 4)
    # the crop is applied before the resize, and equals cropping the frames by hand
    cropped = ResNetFeatures(arch="resnet18", layer="layer2", weights=None, crop=(40, 8, 32, 48))
    cropped.load_state_dict(r18.state_dict())
    frames = _frames(2, 3, 80, 64)
    torch.testing.assert_close(
        cropped(pixels=frames), r18(pixels=frames[..., 40:72, 8:56]), rtol=0, atol=0
    )
    with pytest.raises(ValueError, match=r"crop .* does not fit in the 20x30 frames"):
        cropped(pixels=_frames(3, 20, 30))


# -- layouts ------------------------------------------------------------------------------------
def test_hwc_and_chw_give_identical_features(r18: ResNetFeatures) -> None:
    chw = _frames(4, 3, 32, 48)
    hwc = chw.permute(0, 2, 3, 1).contiguous()
    ref = r18(pixels=chw)
    torch.testing.assert_close(r18(pixels=hwc), ref, rtol=0, atol=0)
    explicit = ResNetFeatures(arch="resnet18", layer="layer2", weights=None, pixel_layout="hwc")
    explicit.load_state_dict(r18.state_dict())
    torch.testing.assert_close(explicit(pixels=hwc), ref, rtol=0, atol=0)
    with pytest.raises(ValueError, match="pixel_layout='hwc' expects 3 channels at dim -1"):
        explicit(pixels=chw)
    with pytest.raises(ValueError, match="ambiguous"):
        r18(pixels=_frames(3, 16, 3))
    with pytest.raises(ValueError, match=r"'pixels' has shape \(2, 4, 16, 16\).*grayscale_stack"):
        r18(pixels=_frames(2, 4, 16, 16))
    with pytest.raises(TypeError, match="dtype torch.int64"):
        r18(pixels=torch.zeros(1, 3, 16, 16, dtype=torch.long))


def test_float_input_matches_uint8(r18: ResNetFeatures) -> None:
    frames = _frames(2, 3, 32, 32)
    torch.testing.assert_close(r18(pixels=frames.float() / 255), r18(pixels=frames))
    with pytest.raises(ValueError, match=r"float entry 'pixels' has values in \[0, 255\]"):
        r18(pixels=frames.float())


def test_grayscale_stack_concatenates_per_frame_features(r18: ResNetFeatures) -> None:
    k = 4
    stack = _frames(2, k, 32, 48)  # [B, k, H, W], as GrayscaleObservation gives
    gray = ResNetFeatures(arch="resnet18", layer="layer2", weights=None, grayscale_stack=True)
    gray.load_state_dict(r18.state_dict())
    out = gray(pixels=stack)
    assert out.shape == (2, k * 128, 4, 6)
    per_frame = [r18(pixels=stack[:, i, None].expand(-1, 3, -1, -1)) for i in range(k)]
    torch.testing.assert_close(out, torch.cat(per_frame, dim=1), rtol=1e-5, atol=1e-5)
    # the stack dim last, with pixel_layout="hwc"
    gray_hwc = ResNetFeatures(
        arch="resnet18", layer="layer2", weights=None, grayscale_stack=True, pixel_layout="hwc"
    )
    gray_hwc.load_state_dict(r18.state_dict())
    torch.testing.assert_close(gray_hwc(pixels=stack.permute(0, 2, 3, 1)), out, rtol=0, atol=0)
    # chunking counts images through the trunk: 1 stack of 4 per chunk here
    torch.testing.assert_close(gray._featurize_tensor(stack, batch_size=5), out)


# -- normalisation and weights -------------------------------------------------------------------
def test_imagenet_constants_match_torchvision() -> None:
    preset = torchvision.models.ResNet50_Weights.IMAGENET1K_V1.transforms()
    assert list(IMAGENET_MEAN) == list(preset.mean)
    assert list(IMAGENET_STD) == list(preset.std)


def test_normalisation_resize_and_file_weights_match_manual_torchvision(
    seeded_file: tuple[torch.nn.Module, str],
) -> None:
    model, path = seeded_file
    t = ResNetFeatures(arch="resnet18", layer="layer3", weights=path, resize=(40, 56))
    frames = _frames(3, 3, 60, 90)
    x = TF.resize(frames.float() / 255, [40, 56], antialias=True)
    x = TF.normalize(x, list(IMAGENET_MEAN), list(IMAGENET_STD))
    with torch.no_grad():
        expected = _manual_trunk(model, x, "layer3")
        unnormalised = _manual_trunk(model, TF.resize(frames.float() / 255, [40, 56]), "layer3")
    out = t(pixels=frames)
    torch.testing.assert_close(out, expected, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(out, unnormalised, atol=1e-2)


@pytest.mark.parametrize("layer", ["layer1", "avgpool"])
def test_state_dict_file_gives_the_saved_model_outputs(
    seeded_file: tuple[torch.nn.Module, str], tmp_path, layer: str
) -> None:
    model, path = seeded_file
    frames = _frames(2, 3, 64, 64)
    x = TF.normalize(frames.float() / 255, list(IMAGENET_MEAN), list(IMAGENET_STD))
    with torch.no_grad():
        expected = _manual_trunk(model, x, layer)
    t = ResNetFeatures(arch="resnet18", layer=layer, weights=path)
    torch.testing.assert_close(t(pixels=frames), expected, rtol=1e-4, atol=1e-5)
    # a trunk-only state dict (entries up to the cut) loads too
    kept = ("conv1", "bn1", "layer1") if layer == "layer1" else None
    if kept is not None:
        trunk_only = {k: v for k, v in model.state_dict().items() if k.split(".")[0] in kept}
        torch.save(trunk_only, tmp_path / "trunk.pt")
        t2 = ResNetFeatures(arch="resnet18", layer=layer, weights=tmp_path / "trunk.pt")
        torch.testing.assert_close(t2(pixels=frames), expected, rtol=1e-4, atol=1e-5)
    assert path in repr(t)


def test_bad_weight_files_are_named(tmp_path) -> None:
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"definitely not a torch file")
    with pytest.raises(ResNetWeightsError, match="could not read weights file '.*corrupt.pt'"):
        ResNetFeatures(arch="resnet18", weights=corrupt)
    r34 = tmp_path / "resnet34.pt"
    torch.save(torchvision.models.resnet34(weights=None).state_dict(), r34)
    with pytest.raises(ResNetWeightsError, match=r"'.*resnet34.pt'.*unexpected keys \['layer1.2"):
        ResNetFeatures(arch="resnet18", layer="layer2", weights=r34)
    r50 = tmp_path / "resnet50.pt"
    torch.save(torchvision.models.resnet50(weights=None).state_dict(), r50)
    with pytest.raises(
        ResNetWeightsError, match=r"'.*resnet50.pt'.*shape mismatches \['layer1.0.conv1"
    ):
        ResNetFeatures(arch="resnet34", layer="layer1", weights=r50)
    partial = tmp_path / "partial.pt"
    sd = torchvision.models.resnet18(weights=None).state_dict()
    torch.save({k: v for k, v in sd.items() if not k.startswith("layer2")}, partial)
    ResNetFeatures(arch="resnet18", layer="layer1", weights=partial)  # layer2 is not needed
    with pytest.raises(ResNetWeightsError, match=r"'.*partial.pt'.*missing keys \['layer2.0"):
        ResNetFeatures(arch="resnet18", layer="layer2", weights=partial)
    prefixed = tmp_path / "prefixed.pt"
    torch.save({f"module.{k}": v for k, v in sd.items()}, prefixed)
    with pytest.raises(ResNetWeightsError, match=r"prefixed.pt.*\['module'\] prefix"):
        ResNetFeatures(arch="resnet18", weights=prefixed)
    not_a_dict = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), not_a_dict)
    with pytest.raises(ResNetWeightsError, match="'.*tensor.pt' holds a Tensor, not a state dict"):
        ResNetFeatures(arch="resnet18", weights=not_a_dict)
    with pytest.raises(FileNotFoundError, match="'.*missing.pt' does not exist"):
        ResNetFeatures(arch="resnet18", weights=tmp_path / "missing.pt")
    with pytest.raises(TypeError, match="weights must be 'imagenet'"):
        ResNetFeatures(arch="resnet18", weights=3)


def test_imagenet_offline_raises_with_instructions(monkeypatch, tmp_path) -> None:
    def offline(*args, **kwargs):
        raise urllib.error.URLError("no network (test)")

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))  # an empty cache
    monkeypatch.setattr(torchvision.models._api, "load_state_dict_from_url", offline)
    with pytest.raises(ResNetWeightsError) as info:
        ResNetFeatures(arch="resnet50", layer="layer3", weights="imagenet")
    msg = str(info.value)
    assert isinstance(info.value, RuntimeError)
    assert isinstance(info.value.__cause__, urllib.error.URLError)
    assert 'torchvision.models.resnet50(weights="IMAGENET1K_V1")' in msg
    assert "resnet50-0676ba61.pth" in msg
    assert f"{tmp_path}/hub/checkpoints/resnet50-0676ba61.pth" in msg
    assert "$TORCH_HOME/hub/checkpoints/" in msg
    assert "weights=/path/to/state_dict.pt" in msg
    assert "weights=None" in msg


def test_imagenet_goes_through_torchvision_loading(monkeypatch) -> None:
    model = _seeded_resnet("resnet18", seed=3)
    urls = []

    def fake_download(url, *args, **kwargs):
        urls.append(url)
        return model.state_dict()

    monkeypatch.setattr(torchvision.models._api, "load_state_dict_from_url", fake_download)
    t = ResNetFeatures(arch="resnet18", layer="avgpool", weights="imagenet")
    assert urls == [torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url]
    frames = _frames(2, 3, 32, 32)
    x = TF.normalize(frames.float() / 255, list(IMAGENET_MEAN), list(IMAGENET_STD))
    with torch.no_grad():
        expected = _manual_trunk(model, x, "avgpool")
    torch.testing.assert_close(t(pixels=frames), expected, rtol=1e-4, atol=1e-5)


def test_unknown_options_list_the_choices() -> None:
    with pytest.raises(ValueError, match=r"unknown arch 'resnet19'.*'resnet18', 'resnet34'"):
        ResNetFeatures(arch="resnet19", weights=None)
    with pytest.raises(ValueError, match=r"unknown layer 'layer5'.*'layer1'.*'avgpool'"):
        ResNetFeatures(arch="resnet18", layer="layer5", weights=None)
    with pytest.raises(ValueError, match=r"unknown pixel_layout 'nhwc'.*'auto', 'chw', 'hwc'"):
        ResNetFeatures(arch="resnet18", weights=None, pixel_layout="nhwc")
    with pytest.raises(ValueError, match="batch_size must be a positive int, got 0"):
        ResNetFeatures(arch="resnet18", weights=None, batch_size=0)
    with pytest.raises(ValueError, match="same length"):
        ResNetFeatures(["pixels", "pixels2"], ["features"], arch="resnet18", weights=None)


# -- frozen -------------------------------------------------------------------------------------
def test_trunk_is_frozen(r18: ResNetFeatures) -> None:
    assert all(not p.requires_grad for p in r18.parameters())
    r18.train()
    assert not r18.trunk.training and all(not m.training for m in r18.trunk.modules())
    stats = {k: v.clone() for k, v in r18.trunk.state_dict().items()}
    frames = torch.rand(4, 3, 32, 32, requires_grad=True)
    with torch.enable_grad():
        out = r18(pixels=frames)
    assert not out.requires_grad and out.grad_fn is None
    for k, v in r18.trunk.state_dict().items():
        assert torch.equal(v, stats[k]), k
    r18.eval()


# -- datasets, chunking, replay buffers ---------------------------------------------------------
def test_featurize_matches_per_item_forward_and_chunking(r18: ResNetFeatures) -> None:
    pixels = _frames(3, 5, 32, 32, 3)
    data = TensorDict(
        pixels=pixels,
        next=TensorDict(pixels=_frames(3, 5, 32, 32, 3, seed=1), batch_size=[3, 5]),
        batch_size=[3, 5],
    )
    out = r18.featurize(data.clone(), batch_size=4)  # 15 frames in 4 chunks
    assert out["features"].shape == (3, 5, 128, 4, 4)
    for i in range(3):
        for j in range(5):
            item = TensorDict(pixels=pixels[i, j], batch_size=[])
            torch.testing.assert_close(
                out["features"][i, j], r18(item)["features"], rtol=1e-5, atol=1e-5
            )
    whole = r18.featurize(data.clone(), batch_size=256)
    torch.testing.assert_close(out["features"], whole["features"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["next", "features"], r18(data["next"].clone())["features"])
    dropped = ResNetFeatures(arch="resnet18", layer="layer2", weights=None, del_keys=True)
    dropped.load_state_dict(r18.state_dict())
    featurized = dropped.featurize(data.clone(), batch_size=7)
    assert "pixels" not in featurized.keys() and ("next", "pixels") not in featurized.keys(True)  # noqa: SIM118
    torch.testing.assert_close(featurized["features"], whole["features"], rtol=1e-5, atol=1e-5)
    with pytest.raises(KeyError, match="entry 'pixels' not found"):
        r18.featurize(TensorDict(observation=torch.zeros(3), batch_size=[]))


def test_chunked_transform_equals_single_pass(r18: ResNetFeatures) -> None:
    frames = _frames(10, 3, 32, 32)
    small = ResNetFeatures(arch="resnet18", layer="layer2", weights=None, batch_size=3)
    small.load_state_dict(r18.state_dict())
    torch.testing.assert_close(small(pixels=frames), r18(pixels=frames), rtol=1e-5, atol=1e-5)


def test_replay_buffer_sample_is_featurized(r18: ResNetFeatures) -> None:
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(16), transform=r18, batch_size=6)
    rb.extend(TensorDict(pixels=_frames(16, 3, 32, 32), index=torch.arange(16), batch_size=[16]))
    sample = rb.sample()
    assert sample["features"].shape == (6, 128, 4, 4)
    torch.testing.assert_close(sample["features"], r18(pixels=sample["pixels"]))
    assert "features" not in rb.storage[:].keys()  # noqa: SIM118 (storage: pixels only)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_trunk_on_cuda_output_on_input_device(r18: ResNetFeatures) -> None:
    gpu = ResNetFeatures(arch="resnet18", layer="layer2", weights=None, device="cuda")
    gpu.load_state_dict(r18.state_dict())
    assert next(gpu.parameters()).device.type == "cuda"
    frames = _frames(5, 3, 32, 32)
    out = gpu(pixels=frames)
    assert out.device.type == "cpu"
    torch.testing.assert_close(out, r18(pixels=frames), rtol=1e-3, atol=1e-3)
    assert gpu(pixels=frames.cuda()).device.type == "cuda"


# -- environments -------------------------------------------------------------------------------
class PixelEnv(EnvBase):
    """A tiny batched env that emits random frames under "pixels" (uint8, or float / ``scale``)."""

    def __init__(
        self,
        *,
        frame_shape=(3, 32, 48),
        batch_size=(),
        seed: int = 0,
        dtype: torch.dtype = torch.uint8,
        scale: float = 255.0,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        shape = self.batch_size
        self.frame_shape = tuple(frame_shape)
        self.frame_dtype, self.scale = dtype, scale
        high = 255 if dtype == torch.uint8 else 255 / scale
        self.observation_spec = Composite(
            pixels=Bounded(0, high, shape=(*shape, *frame_shape), dtype=dtype), shape=shape
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*shape, 1))
        self.reward_spec = Unbounded(shape=(*shape, 1))
        flag = Categorical(2, shape=(*shape, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=shape
        )
        self._generator = torch.Generator()
        self._set_seed(seed)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))

    def _obs(self) -> TensorDict:
        pixels = torch.randint(
            0, 256, (*self.batch_size, *self.frame_shape), generator=self._generator
        ).to(torch.uint8)
        if self.frame_dtype != torch.uint8:
            pixels = pixels.to(self.frame_dtype) / self.scale
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            pixels=pixels,
            done=done,
            terminated=done.clone(),
            truncated=done.clone(),
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return self._obs()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self._obs()
        out.set("reward", torch.zeros(*self.batch_size, 1, device=self.device))
        return out


def _transform(*, layer: str = "layer2", **kwargs) -> ResNetFeatures:
    return ResNetFeatures(arch="resnet18", layer=layer, weights=None, **kwargs)


def test_check_env_specs_single_env() -> None:
    env = TransformedEnv(PixelEnv(frame_shape=(3, 32, 48)), _transform())
    check_env_specs(env)
    assert env.observation_spec["features"].shape == (128, 4, 6)
    rollout = env.rollout(3)
    assert rollout["features"].shape == (3, 128, 4, 6)
    assert rollout["next", "features"].shape == (3, 128, 4, 6)
    torch.testing.assert_close(
        rollout["next", "features"], env.transform(pixels=rollout["next", "pixels"])
    )


def test_check_env_specs_batched_hwc_del_keys() -> None:
    env = TransformedEnv(
        PixelEnv(frame_shape=(48, 64, 3), batch_size=[4]), _transform(del_keys=True, flatten=True)
    )
    check_env_specs(env)
    assert env.observation_spec["features"].shape == (4, 128 * 6 * 8)
    assert "pixels" not in env.observation_spec.keys()  # noqa: SIM118
    rollout = env.rollout(2)
    assert rollout["features"].shape == (4, 2, 128 * 6 * 8)
    assert "pixels" not in rollout.keys() and ("next", "pixels") not in rollout.keys(True)  # noqa: SIM118


def test_check_env_specs_grayscale_stack_and_missing_key() -> None:
    env = TransformedEnv(
        PixelEnv(frame_shape=(4, 32, 32), batch_size=[2]), _transform(grayscale_stack=True)
    )
    check_env_specs(env)
    assert env.observation_spec["features"].shape == (2, 4 * 128, 4, 4)
    bad = TransformedEnv(PixelEnv(), ResNetFeatures(["image"], arch="resnet18", weights=None))
    with pytest.raises(KeyError, match="entry 'image' not found in the observation spec"):
        bad.observation_spec  # noqa: B018


def _make_env() -> TransformedEnv:
    return TransformedEnv(PixelEnv(frame_shape=(3, 32, 32)), _transform(layer="avgpool"))


def test_check_env_specs_parallel_env() -> None:
    # the transform in each worker, and the transform on the batched env
    env = ParallelEnv(2, _make_env, mp_start_method="fork")
    outer = TransformedEnv(
        ParallelEnv(
            2, functools.partial(PixelEnv, frame_shape=(32, 32, 3)), mp_start_method="fork"
        ),
        _transform(layer="layer3"),
    )
    try:
        check_env_specs(env)
        assert env.observation_spec["features"].shape == (2, 512)
        assert env.rollout(2)["next", "features"].shape == (2, 2, 512)
        check_env_specs(outer)
        assert outer.observation_spec["features"].shape == (2, 256, 2, 2)
        assert outer.rollout(2)["next", "features"].shape == (2, 2, 256, 2, 2)
    finally:
        env.close()
        outer.close()


# -- no host sync per step ----------------------------------------------------------------------
@pytest.fixture
def aminmax_calls(monkeypatch) -> list[torch.Size]:
    """Shapes of the tensors passed to torch.aminmax (the range check's host read-back)."""
    calls, aminmax = [], torch.aminmax

    def counting(x, *args, **kwargs):
        calls.append(x.shape)
        return aminmax(x, *args, **kwargs)

    monkeypatch.setattr(torch, "aminmax", counting)
    return calls


def test_env_steps_check_the_float_range_only_once(aminmax_calls: list) -> None:
    env = TransformedEnv(PixelEnv(dtype=torch.float32, batch_size=[2]), _transform())
    check_env_specs(env)  # the spec alone reads no values
    first = len(aminmax_calls)
    assert first == 1  # check_env_specs' reset checked the first float frames
    env.rollout(6)
    env.rollout(4)
    assert len(aminmax_calls) == first  # 2 resets and 10 steps later: no other check
    # direct calls (a batch, a replay-buffer sample, featurize) check every batch
    env.transform(pixels=torch.rand(3, 3, 32, 48))
    env.transform.featurize(TensorDict(pixels=torch.rand(2, 3, 32, 48), batch_size=[2]))
    assert len(aminmax_calls) == first + 2
    # uint8 frames never need the check
    TransformedEnv(PixelEnv(batch_size=[2]), _transform()).rollout(3)
    assert len(aminmax_calls) == first + 2


def test_check_range_options(aminmax_calls: list) -> None:
    always = TransformedEnv(PixelEnv(dtype=torch.float32), _transform(check_range="always"))
    always.rollout(5)  # a reset and 5 steps, each checked
    assert len(aminmax_calls) == 6
    never = TransformedEnv(
        PixelEnv(dtype=torch.float32, scale=1.0), _transform(check_range="never")
    )
    never.rollout(3)  # values in [0, 255] pass unchecked
    never.transform(pixels=torch.rand(2, 3, 32, 48))
    assert len(aminmax_calls) == 6
    with pytest.raises(ValueError, match=r"unknown check_range 'sometimes'.*'first', 'always'"):
        _transform(check_range="sometimes")


def test_out_of_range_floats_fail_at_the_first_env_call() -> None:
    env = TransformedEnv(PixelEnv(dtype=torch.float32, scale=1.0), _transform())
    for _ in range(2):  # a failed check does not mark the key as checked
        with pytest.raises(ValueError, match=r"float entry 'pixels' has values in \[0, 255\]"):
            env.reset()


# -- the spec from shapes -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("arch", "layer", "frame_shape", "options"),
    [
        ("resnet18", "layer1", (3, 64, 96), {}),
        ("resnet18", "avgpool", (3, 60, 90), {"resize": (40, 56)}),
        ("resnet18", "layer3", (37, 53, 3), {"crop": (1, 2, 30, 41), "resize": (33, 47)}),
        ("resnet18", "layer2", (4, 32, 32), {"grayscale_stack": True, "flatten": True}),
        ("resnet34", "layer4", (110, 200, 3), {"pixel_layout": "hwc"}),
        ("resnet50", "layer3", (3, 128, 240), {"crop": (10, 20, 110, 200)}),
    ],
)
def test_spec_is_computed_from_shapes_and_matches_the_output(
    arch: str, layer: str, frame_shape: tuple, options: dict
) -> None:
    t = ResNetFeatures(arch=arch, layer=layer, weights=None, **options)
    devices = []
    t.trunk.register_forward_pre_hook(lambda module, args: devices.append(args[0].device.type))
    env = TransformedEnv(PixelEnv(frame_shape=frame_shape, batch_size=[2]), t)
    spec = env.observation_spec["features"]
    shape = t.feature_shape(frame_shape)
    assert devices and set(devices) == {"meta"}  # the trunk ran, on shapes only
    assert spec.shape == (2, *shape) and spec.dtype == torch.float32
    out = env.reset()["features"]
    assert devices[-1] == "cpu"
    assert out.shape == spec.shape and out.dtype == spec.dtype
    assert spec.is_in(out)


# -- the help text's commands run when pasted ---------------------------------------------------
def test_offline_help_commands_run_when_pasted(monkeypatch, tmp_path) -> None:
    def offline(*args, **kwargs):
        raise urllib.error.URLError("no network (test)")

    torch_home = tmp_path / "it's a torch home"  # a quote and a space, to test the quoting
    monkeypatch.setenv("TORCH_HOME", str(torch_home))
    monkeypatch.setattr(torchvision.models._api, "load_state_dict_from_url", offline)
    with pytest.raises(ResNetWeightsError) as info:
        ResNetFeatures(arch="resnet18", layer="layer1", weights="IMAGENET1K_V1")
    commands = [ln.strip() for ln in str(info.value).splitlines() if ln.startswith(" " * 7)]
    assert [c.split()[0] for c in commands] == ["python", "mkdir", "cp", "python"]
    for command in commands:
        syntax = subprocess.run(["bash", "-n", "-c", command], capture_output=True, text=True)
        assert syntax.returncode == 0, (command, syntax.stderr)
    # the python -c code, as bash passes it, runs (offline: the builder records its weights)
    seen = []
    builder = torchvision.models.resnet18

    def resnet18(*, weights=None):
        seen.append(torchvision.models.ResNet18_Weights.verify(weights))
        return builder(weights=None)

    monkeypatch.setattr(torchvision.models, "resnet18", resnet18)
    monkeypatch.chdir(tmp_path)
    for command in (commands[0], commands[3]):
        argv = shlex.split(command)
        assert argv[:2] == ["python", "-c"] and len(argv) == 3, argv
        exec(compile(argv[2], "<help command>", "exec"), {})
    assert seen == [torchvision.models.ResNet18_Weights.IMAGENET1K_V1] * 2
    # the state-dict file it writes is one the transform loads
    ResNetFeatures(arch="resnet18", layer="layer1", weights="state_dict.pt")
    # mkdir and cp put the cached file where torchvision looks for it
    filename = torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url.rsplit("/", 1)[-1]
    (tmp_path / filename).write_bytes(b"weights")
    for command in commands[1:3]:
        subprocess.run(["bash", "-c", command], check=True, cwd=tmp_path)
    assert (torch_home / "hub" / "checkpoints" / filename).read_bytes() == b"weights"


# -- devices ------------------------------------------------------------------------------------
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_trunk_follows_its_module_device_both_ways(r18: ResNetFeatures) -> None:
    t = _transform()
    t.load_state_dict(r18.state_dict())
    frames = _frames(3, 3, 32, 48)
    expected = r18(pixels=frames)
    t.to("cuda")
    assert {p.device.type for p in t.parameters()} == {"cuda"}
    assert {b.device.type for b in t.buffers()} == {"cuda"}
    assert t(pixels=frames).device.type == "cpu"
    torch.testing.assert_close(t(pixels=frames), expected, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(t(pixels=frames.cuda()).cpu(), expected, rtol=1e-3, atol=1e-3)
    assert t.feature_shape((3, 32, 48)) == expected.shape[1:]  # meta, from a CUDA trunk
    t.to("cpu")  # and back: nothing kept the CUDA device
    torch.testing.assert_close(t(pixels=frames), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_env_steps_have_no_host_sync() -> None:
    env = TransformedEnv(
        PixelEnv(dtype=torch.float32, batch_size=[2], device="cuda"), _transform(device="cuda")
    )
    check_env_specs(env)
    assert env.observation_spec["features"].device.type == "cuda"
    td = env.rollout(2)  # the first float frames were range-checked here
    assert td["next", "features"].device.type == "cuda"
    frames = torch.rand(2, 3, 32, 48, device="cuda")
    nxt = TensorDict(pixels=frames, batch_size=[2], device="cuda")
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(3):  # what TransformedEnv.step runs after the base env's step
            out = env.transform._step(td[:, 0], nxt.clone())
    finally:
        torch.cuda.set_sync_debug_mode("default")
    torch.testing.assert_close(out["features"], env.transform(pixels=frames))

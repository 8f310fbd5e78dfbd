"""Tests of the SimCLR trunk pre-training: loss, reproducibility, ResNetFeatures loading, CLI."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchvision.transforms import v2

from infogail_trl.data import DemoWriter, ensure_circles_demos
from infogail_trl.transforms.resnet_features import ResNetFeatures
from infogail_trl.transforms.trunk_pretraining import (
    driving_augmentation,
    main,
    nt_xent_loss,
    pretrain_trunk,
)


def _frames(n: int = 8, h: int = 16, w: int = 24, seed: int = 0) -> torch.Tensor:
    """Distinct blocky frames (4x4 blocks of random colours), uint8 [n, 3, h, w]."""
    g = torch.Generator().manual_seed(seed)
    blocks = torch.randint(0, 256, (n, 3, h // 4, w // 4), generator=g, dtype=torch.uint8)
    return blocks.repeat_interleave(4, 2).repeat_interleave(4, 3)


# a cheap augmentation (the default's colour jitter costs more than these tiny trunks)
_CROP = v2.RandomResizedCrop((16, 24), scale=(0.7, 1.0), antialias=True)


def test_nt_xent_prefers_matching_pairs() -> None:
    g = torch.Generator().manual_seed(0)
    z = torch.randn(16, 8, generator=g)
    matched = nt_xent_loss(z, z + 0.01 * torch.randn(16, 8, generator=g))
    shuffled = nt_xent_loss(z, z.roll(3, 0))
    assert matched < shuffled
    # 2n - 1 candidates: a uniform guess scores log(2n - 1)
    same = torch.ones(16, 8)
    assert nt_xent_loss(same, same).item() == pytest.approx(torch.log(torch.tensor(31.0)).item())
    with pytest.raises(ValueError, match="same shape"):
        nt_xent_loss(z, z[:4])


def test_pretraining_reduces_the_loss() -> None:
    losses: list[float] = []
    pretrain_trunk(
        _frames(),
        layer="layer1",
        epochs=12,
        batch_size=8,
        lr=3e-3,
        augmentation=_CROP,
        callback=lambda step, loss: losses.append(loss),
    )
    assert len(losses) == 12
    first, last = sum(losses[:4]) / 4, sum(losses[-4:]) / 4
    assert last < first - 0.3, losses


def test_same_seed_same_weights_and_features_differ_from_random(tmp_path) -> None:
    frames = _frames()
    kwargs = dict(layer="layer1", epochs=1, batch_size=4, augmentation=_CROP)
    a = pretrain_trunk(frames, seed=1, **kwargs)
    b = pretrain_trunk(frames, seed=1, **kwargs)
    c = pretrain_trunk(frames, seed=2, **kwargs)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["conv1.weight"], c["conv1.weight"])
    assert {k.split(".")[0] for k in a} == {"conv1", "bn1", "layer1"}
    # the BatchNorm statistics were learnt from the frames, not left at their initial values
    assert not torch.equal(a["bn1.running_mean"], torch.zeros_like(a["bn1.running_mean"]))
    torch.save(a, tmp_path / "trunk.pt")
    pixels = TensorDict(pixels=frames, batch_size=[len(frames)])
    pre = ResNetFeatures(arch="resnet18", layer="layer1", weights=tmp_path / "trunk.pt")
    rnd = ResNetFeatures(arch="resnet18", layer="layer1", weights=None, seed=1)
    assert pre.trunk.conv1.weight.equal(a["conv1.weight"])
    f_pre, f_rnd = pre(pixels.clone())["features"], rnd(pixels.clone())["features"]
    assert f_pre.shape == f_rnd.shape == (8, 64, 4, 6)
    assert not torch.allclose(f_pre, f_rnd, atol=1e-3)
    # a deeper cut than was trained is refused (missing keys), not silently random
    with pytest.raises(RuntimeError, match="missing keys"):
        ResNetFeatures(arch="resnet18", layer="layer2", weights=tmp_path / "trunk.pt")


def test_validation() -> None:
    with pytest.raises(TypeError, match="uint8"):
        pretrain_trunk(torch.rand(4, 3, 16, 16))
    with pytest.raises(ValueError, match=r"\[N, 3, H, W\]"):
        pretrain_trunk(torch.zeros(4, 16, 16, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="method"):
        pretrain_trunk(_frames(), method="byol")
    with pytest.raises(ValueError, match="layer"):
        pretrain_trunk(_frames(), layer="layer9")
    with pytest.raises(ValueError, match="size"):
        driving_augmentation((0, 10))


def _pixel_demos(path) -> None:
    with DemoWriter(path, metadata={"mode_names": ["left", "right"]}) as writer:
        for episode, mode in enumerate((0, 1)):
            frames = _frames(n=6, h=32, w=48, seed=episode)
            writer.write_episode(
                TensorDict(pixels=frames, mode=torch.full((6,), mode), batch_size=[6])
            )


def test_cli_writes_a_loadable_trunk_and_its_settings(tmp_path, capsys) -> None:
    demos, out = tmp_path / "demos.mcap", tmp_path / "out" / "trunk.pt"
    _pixel_demos(demos)
    argv = ["--demos", str(demos), "--layer", "layer1", "--resize", "16", "24"]
    argv += ["--epochs", "1", "--batch-size", "4", "--out", str(out)]
    assert main(argv) == 0
    assert "wrote" in capsys.readouterr().out
    info = json.loads((tmp_path / "out" / "trunk.pt.json").read_text())
    assert (info["frames"], info["steps"], info["resize"], info["layer"]) == (
        12,
        3,
        [16, 24],
        "layer1",
    )
    trunk = ResNetFeatures(arch="resnet18", layer="layer1", weights=out, resize=(16, 24))
    assert trunk.weights_source == str(out)
    assert [p.name for p in (tmp_path / "out").iterdir() if p.name.endswith(".tmp")] == []


def test_cli_errors_on_a_file_without_pixels(tmp_path, capsys) -> None:
    demos = ensure_circles_demos(
        tmp_path / "circles.mcap", episodes_per_mode=1, horizon=4, speed=0.02, seed=0
    )
    out = tmp_path / "trunk.pt"
    assert main(["--demos", str(demos), "--epochs", "1", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "'pixels'" in err and "circles.mcap" in err and "not stored" in err
    assert not out.exists()

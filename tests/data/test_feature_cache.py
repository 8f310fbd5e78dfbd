"""The feature cache of a demo file: reuse, keys, damaged / incomplete / interrupted caches."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

import infogail_trl.data.feature_cache as feature_cache
from infogail_trl.data import DemoWriter, load_demos
from infogail_trl.data.feature_cache import FeatureCacheError, cached_features, feature_cache_key
from infogail_trl.transforms import ResNetFeatures


def _write_demos(path: Path, *, seed: int, episodes: int = 2, steps: int = 3) -> Path:
    g = torch.Generator().manual_seed(seed)
    with DemoWriter(path) as writer:
        for _ in range(episodes):
            pixels = torch.randint(0, 256, (steps, 3, 32, 64), generator=g, dtype=torch.uint8)
            writer.write_episode(TensorDict(pixels=pixels, batch_size=[steps]))
    return path


@pytest.fixture(scope="module")
def trunk() -> ResNetFeatures:
    return ResNetFeatures(arch="resnet18", layer="layer1", weights=None, seed=0)


@pytest.fixture
def demo_file(tmp_path) -> Path:
    return _write_demos(tmp_path / "demo.mcap", seed=0)


def _only_cache_folder(cache_root: Path) -> Path:
    folders = list(cache_root.iterdir())
    assert len(folders) == 1, folders
    return folders[0]


def test_first_call_computes_then_the_cache_is_read(demo_file, trunk, monkeypatch):
    demos = load_demos(demo_file)
    first = cached_features(demos, trunk, demo_path=demo_file, batch_size=4)
    expected = trunk(demos.select("pixels").clone())["features"]
    assert first["features"].shape == (6, 64, 8, 16)
    torch.testing.assert_close(first["features"].contiguous(), expected)
    folder = _only_cache_folder(Path(f"{demo_file}.features"))  # the default cache_dir
    assert folder.name == feature_cache_key(demo_file, trunk)
    assert (folder / "checksum.json").is_file()

    def no_trunk(*args, **kwargs):
        raise AssertionError("the trunk ran although the features are cached")

    monkeypatch.setattr(trunk, "featurize", no_trunk)
    again = cached_features(demos, trunk, demo_path=demo_file)
    assert torch.equal(again["features"], first["features"])


def test_explicit_cache_dir(demo_file, trunk, tmp_path):
    demos = load_demos(demo_file)
    cached_features(demos, trunk, demo_path=demo_file, cache_dir=tmp_path / "cache")
    assert _only_cache_folder(tmp_path / "cache").name == feature_cache_key(demo_file, trunk)
    assert not Path(f"{demo_file}.features").exists()


def test_the_key_follows_the_file_bytes_and_the_trunk(demo_file, trunk, tmp_path):
    key = feature_cache_key(demo_file, trunk)
    assert len(key) == 24 and key == feature_cache_key(demo_file, trunk)
    copy = tmp_path / "copy.mcap"
    shutil.copy(demo_file, copy)
    assert feature_cache_key(copy, trunk) == key  # bytes, not the path
    other = _write_demos(tmp_path / "other.mcap", seed=1)
    assert feature_cache_key(other, trunk) != key
    trunks = {
        "layer": ResNetFeatures(arch="resnet18", layer="layer2", weights=None, seed=0),
        "seed": ResNetFeatures(arch="resnet18", layer="layer1", weights=None, seed=1),
        "resize": ResNetFeatures(arch="resnet18", layer="layer1", weights=None, resize=(16, 32)),
    }
    keys = {name: feature_cache_key(demo_file, t) for name, t in trunks.items()}
    assert key not in keys.values() and len(set(keys.values())) == 3, keys


def test_a_damaged_cache_raises_naming_its_folder(demo_file, trunk):
    demos = load_demos(demo_file)
    cached_features(demos, trunk, demo_path=demo_file)
    folder = _only_cache_folder(Path(f"{demo_file}.features"))
    memmap = folder / "features.memmap"
    data = bytearray(memmap.read_bytes())
    data[len(data) // 2] ^= 0xFF
    memmap.write_bytes(bytes(data))
    with pytest.raises(FeatureCacheError, match="damaged") as err:
        cached_features(demos, trunk, demo_path=demo_file)
    assert str(folder) in str(err.value) and "features.memmap" in str(err.value)


def test_a_cache_without_its_checksum_raises(demo_file, trunk):
    demos = load_demos(demo_file)
    cached_features(demos, trunk, demo_path=demo_file)
    folder = _only_cache_folder(Path(f"{demo_file}.features"))
    (folder / "checksum.json").unlink()
    with pytest.raises(FeatureCacheError, match="incomplete") as err:
        cached_features(demos, trunk, demo_path=demo_file)
    assert str(folder) in str(err.value)


def test_a_cache_with_an_extra_file_raises(demo_file, trunk):
    demos = load_demos(demo_file)
    cached_features(demos, trunk, demo_path=demo_file)
    folder = _only_cache_folder(Path(f"{demo_file}.features"))
    (folder / "stray.memmap").write_bytes(b"\0")
    with pytest.raises(FeatureCacheError, match="stray.memmap"):
        cached_features(demos, trunk, demo_path=demo_file)


def _raise(*args, **kwargs):
    raise OSError("disk full")


@pytest.mark.parametrize(
    "target, name",
    [(TensorDict, "memmap"), (feature_cache, "_folder_checksums")],
    ids=["in-memmap", "after-memmap"],
)
def test_a_crash_mid_write_leaves_no_cache(demo_file, trunk, monkeypatch, target, name):
    demos = load_demos(demo_file)
    cache_root = Path(f"{demo_file}.features")
    with monkeypatch.context() as patch:
        patch.setattr(target, name, _raise)
        with pytest.raises(OSError, match="disk full"):
            cached_features(demos, trunk, demo_path=demo_file)
    assert list(cache_root.iterdir()) == []  # neither the folder nor its temporary copy
    features = cached_features(demos, trunk, demo_path=demo_file)  # computed again
    assert features.shape == (6,)
    assert _only_cache_folder(cache_root).name == feature_cache_key(demo_file, trunk)


def test_demos_of_another_batch_than_the_cache_raise(demo_file, trunk):
    demos = load_demos(demo_file)
    cached_features(demos, trunk, demo_path=demo_file)
    with pytest.raises(FeatureCacheError, match=r"batch \(6,\).*batch \(4,\)"):
        cached_features(demos[:4], trunk, demo_path=demo_file)


def test_a_cache_of_other_out_keys_raises(demo_file, trunk, tmp_path):
    demos = load_demos(demo_file)
    cached_features(demos, trunk, demo_path=demo_file)
    folder = _only_cache_folder(Path(f"{demo_file}.features"))
    renamed = TensorDict.load_memmap(folder).rename_key_("features", "other").clone()
    shutil.rmtree(folder)
    renamed.memmap(folder)
    checksums = feature_cache._folder_checksums(folder)
    (folder / "checksum.json").write_text(json.dumps(checksums))
    with pytest.raises(FeatureCacheError, match=r"need \['features'\]"):
        cached_features(demos, trunk, demo_path=demo_file)


def test_bad_arguments_raise(demo_file, trunk, tmp_path):
    demos = load_demos(demo_file)
    with pytest.raises(ValueError, match="batch_size must be a positive int, got 0"):
        cached_features(demos, trunk, demo_path=demo_file, batch_size=0)
    with pytest.raises(KeyError, match="lack \\['pixels'\\]"):
        cached_features(demos.exclude("pixels"), trunk, demo_path=demo_file)
    with pytest.raises(FileNotFoundError):
        cached_features(demos, trunk, demo_path=tmp_path / "missing.mcap")
    assert not any(Path(f"{demo_file}.features").glob("*"))


def test_every_piece_of_a_file_is_verified(demo_file, trunk, monkeypatch):
    monkeypatch.setattr(feature_cache, "_HASH_CHUNK", 4096)  # many pieces, hashed in threads
    demos = load_demos(demo_file)
    cached_features(demos, trunk, demo_path=demo_file)
    folder = _only_cache_folder(Path(f"{demo_file}.features"))
    stored = json.loads((folder / "checksum.json").read_text())
    memmap = folder / "features.memmap"
    size = memmap.stat().st_size
    assert stored["format"] == 2 and stored["chunk_bytes"] == 4096
    assert stored["files"]["features.memmap"]["size"] == size
    assert len(stored["files"]["features.memmap"]["sha256"]) == -(-size // 4096) > 2
    data = bytearray(memmap.read_bytes())
    data[-1] ^= 0x01  # one bit of the last piece
    memmap.write_bytes(bytes(data))
    with pytest.raises(FeatureCacheError, match=r"damaged .*features\.memmap"):
        cached_features(demos, trunk, demo_path=demo_file)
    memmap.write_bytes(bytes(data[:-1]))  # truncated
    with pytest.raises(FeatureCacheError, match=r"damaged .*features\.memmap"):
        cached_features(demos, trunk, demo_path=demo_file)


def test_a_cache_is_hashed_once_when_written_and_at_every_load(demo_file, trunk, monkeypatch):
    calls = []
    checksums = feature_cache._folder_checksums
    monkeypatch.setattr(
        feature_cache, "_folder_checksums", lambda *a, **k: calls.append(1) or checksums(*a, **k)
    )
    demos = load_demos(demo_file)
    first = cached_features(demos, trunk, demo_path=demo_file)
    assert len(calls) == 1  # written, not hashed again to be read back
    again = cached_features(demos, trunk, demo_path=demo_file)
    assert len(calls) == 2 and torch.equal(again["features"], first["features"])


def test_a_cache_with_one_checksum_per_file_is_still_verified(demo_file, trunk):
    demos = load_demos(demo_file)
    first = cached_features(demos, trunk, demo_path=demo_file)
    folder = _only_cache_folder(Path(f"{demo_file}.features"))
    format1 = {
        p.name: feature_cache.file_sha256(p) for p in folder.iterdir() if p.name != "checksum.json"
    }
    (folder / "checksum.json").write_text(json.dumps(format1))
    assert torch.equal(
        cached_features(demos, trunk, demo_path=demo_file)["features"], first["features"]
    )
    memmap = folder / "features.memmap"
    data = bytearray(memmap.read_bytes())
    data[len(data) // 3] ^= 0x10
    memmap.write_bytes(bytes(data))
    with pytest.raises(FeatureCacheError, match=r"damaged .*features\.memmap"):
        cached_features(demos, trunk, demo_path=demo_file)


@pytest.mark.parametrize("text", ["{not json", "[]", '{"format": 3}', '{"format": 2}'])
def test_a_damaged_checksum_file_raises(demo_file, trunk, text):
    demos = load_demos(demo_file)
    cached_features(demos, trunk, demo_path=demo_file)
    folder = _only_cache_folder(Path(f"{demo_file}.features"))
    (folder / "checksum.json").write_text(text)
    with pytest.raises(FeatureCacheError, match="damaged checksum.json") as err:
        cached_features(demos, trunk, demo_path=demo_file)
    assert str(folder) in str(err.value)

"""Features of a demonstration file, computed once and cached as a memory-mapped TensorDict.

A frozen trunk (:class:`~infogail_trl.transforms.ResNetFeatures`) gives the same features of the
same frames every time, so the expert's features are computed once per (demo file, trunk) and
kept next to the file: ``<demo>.features/<key>/`` holds a memory-mapped TensorDict
(``TensorDict.memmap``) of the out_keys, ``[N, *feature_shape]``, in the order
:func:`~infogail_trl.data.load_demos` returns the steps. ``key`` is a hash of the demo file's
bytes and of everything that changes the features (architecture, cut, weights and their bytes,
crop, resize, flatten), so a changed file or trunk never reuses stale features.

A cache is written under a temporary name and renamed when complete, with a ``checksum.json``
of its files' SHA-256: a crash mid-write leaves no cache, and a damaged cache raises
:class:`FeatureCacheError` (delete the folder to recompute) instead of giving wrong features.

Example:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from infogail_trl.data import DemoWriter, load_demos
    >>> from infogail_trl.data.feature_cache import cached_features
    >>> from infogail_trl.transforms import ResNetFeatures
    >>> path = tempfile.mkdtemp() + "/demo.mcap"
    >>> with DemoWriter(path) as w:
    ...     _ = w.write_episode(TensorDict(
    ...         pixels=torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8), batch_size=[4]))
    >>> demos = load_demos(path)
    >>> trunk = ResNetFeatures(arch="resnet18", layer="layer1", weights=None)
    >>> first = cached_features(demos, trunk, demo_path=path)
    >>> again = cached_features(demos, trunk, demo_path=path)  # read from the cache
    >>> first["features"].shape, bool((first["features"] == again["features"]).all())
    (torch.Size([4, 64, 8, 8]), True)
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["FeatureCacheError", "cached_features", "feature_cache_key", "file_sha256"]

_CHECKSUM = "checksum.json"
_CHUNK = 1 << 20


class FeatureCacheError(RuntimeError):
    """A feature cache folder that is incomplete, damaged or of other demonstrations."""


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 of a file's bytes (hex)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _trunk_description(transform: Any) -> dict[str, Any]:
    weights = str(transform.weights_source)
    description = {
        "class": type(transform).__name__,
        "arch": transform.arch,
        "layer": transform.layer,
        "weights": weights,
        "resize": list(transform.resize) if transform.resize is not None else None,
        "crop": list(transform.crop) if transform.crop is not None else None,
        "flatten": transform.flatten,
        "grayscale_stack": transform.grayscale_stack,
        "in_keys": [str(k) for k in transform.in_keys],
        "out_keys": [str(k) for k in transform.out_keys],
    }
    if Path(weights).is_file():
        description["weights_sha256"] = file_sha256(weights)
    return description


def feature_cache_key(demo_path: str | os.PathLike[str], transform: Any) -> str:
    """The cache key of ``transform``'s features of the file ``demo_path`` (24 hex digits)."""
    payload = json.dumps(
        {"demos_sha256": file_sha256(demo_path), "trunk": _trunk_description(transform)},
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def _folder_checksums(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): file_sha256(p)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != _CHECKSUM
    }


def _load(folder: Path, demos: TensorDictBase, out_keys: list) -> TensorDict:
    checksum_file = folder / _CHECKSUM
    if not checksum_file.is_file():
        raise FeatureCacheError(
            f"{folder}: feature cache without {_CHECKSUM} (incomplete); delete the folder to "
            "recompute it"
        )
    stored = json.loads(checksum_file.read_text())
    found = _folder_checksums(folder)
    if found != stored:
        bad = sorted(k for k in set(stored) | set(found) if stored.get(k) != found.get(k))
        raise FeatureCacheError(
            f"{folder}: feature cache damaged (files differing from {_CHECKSUM}: {bad}); delete "
            "the folder to recompute it"
        )
    features = TensorDict.load_memmap(folder)
    if features.batch_size != demos.batch_size or any(k not in features for k in out_keys):
        raise FeatureCacheError(
            f"{folder}: feature cache of batch {tuple(features.batch_size)} with keys "
            f"{sorted(map(str, features.keys()))}; the demonstrations have batch "
            f"{tuple(demos.batch_size)} and need {out_keys}: delete the folder to recompute it"
        )
    return features


def cached_features(
    demos: TensorDictBase,
    transform: Any,
    *,
    demo_path: str | os.PathLike[str],
    cache_dir: str | os.PathLike[str] | None = None,
    batch_size: int | None = None,
) -> TensorDict:
    """The out_keys of ``transform`` (a frozen :class:`ResNetFeatures`) for ``demos``, cached.

    ``demos`` are all the steps of ``demo_path`` as :func:`~infogail_trl.data.load_demos` gives
    them (``[N]``, with the transform's in_keys). Returns a memory-mapped TensorDict ``[N]`` of
    the out_keys, computed on the first call and read from ``cache_dir`` (default:
    ``<demo_path>.features``) afterwards.
    """
    demo_path = Path(demo_path)
    cache_root = Path(cache_dir) if cache_dir is not None else Path(f"{demo_path}.features")
    folder = cache_root / feature_cache_key(demo_path, transform)
    out_keys = list(transform.out_keys)
    if folder.exists():
        return _load(folder, demos, out_keys)
    missing = [k for k in transform.in_keys if k not in demos.keys(True)]
    if missing:
        raise KeyError(
            f"cached_features: the demonstrations of {demo_path} lack {missing} (the "
            f"transform's in_keys); they hold {sorted(map(str, demos.keys(True)))}"
        )
    frames = demos.select(*transform.in_keys)
    with torch.no_grad():
        features = transform.featurize(frames, batch_size=batch_size, include_next=False)
    features = features.select(*out_keys)
    cache_root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=cache_root, prefix=f".{folder.name}.", suffix=".tmp"))
    try:
        features.memmap(tmp, num_threads=0)
        (tmp / _CHECKSUM).write_text(json.dumps(_folder_checksums(tmp), sort_keys=True))
        try:
            os.rename(tmp, folder)
        except OSError:  # another process finished the same cache first
            if not folder.exists():
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return _load(folder, demos, out_keys)

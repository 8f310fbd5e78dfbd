"""Features of a demonstration file, computed once and cached as a memory-mapped TensorDict.

A frozen trunk (:class:`~infogail_trl.transforms.ResNetFeatures`) gives the same features of the
same frames every time, so the expert's features are computed once per (demo file, trunk) and
kept next to the file: ``<demo>.features/<key>/`` holds a memory-mapped TensorDict
(``TensorDict.memmap``) of the out_keys, ``[N, *feature_shape]``, in the order
:func:`~infogail_trl.data.load_demos` returns the steps. ``key`` is a hash of the demo file's
bytes and of everything that changes the features (architecture, cut, weights and their bytes,
crop, resize, flatten), so a changed file or trunk never reuses stale features.

A cache is written under a temporary name and renamed when complete, with a ``checksum.json``
of its files' sizes and SHA-256 (one per 16 MiB piece, so that a load verifies the pieces in
parallel threads; caches written with one SHA-256 per file are still read and verified): a
crash mid-write leaves no cache, and a damaged cache raises :class:`FeatureCacheError` (delete
the folder to recompute) instead of giving wrong features. Every load verifies every byte; the
load that follows a write does not hash the files a second time.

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
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["FeatureCacheError", "cached_features", "feature_cache_key", "file_sha256"]

_CHECKSUM = "checksum.json"
_CHUNK = 1 << 20
#: ``checksum.json`` format: the SHA-256 of each ``_HASH_CHUNK`` bytes of every file (format 1,
#: a flat ``{file: sha256}``, is still verified)
_FORMAT = 2
_HASH_CHUNK = 16 << 20
_MAX_HASH_THREADS = 8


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


def _cache_files(folder: Path) -> list[Path]:
    return [p for p in sorted(folder.rglob("*")) if p.is_file() and p.name != _CHECKSUM]


def _piece_sha256(path: Path, offset: int, size: int) -> str:
    with open(path, "rb") as f:  # reading and hashing release the GIL: threads run in parallel
        f.seek(offset)
        return hashlib.sha256(f.read(size)).hexdigest()


def _hash_threads() -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, _MAX_HASH_THREADS))


def _folder_checksums(folder: Path, *, chunk_bytes: int | None = None) -> dict[str, Any]:
    """What ``checksum.json`` holds (format 2): each file's size and the SHA-256 of each of its
    ``chunk_bytes`` pieces, hashed in parallel threads."""
    chunk_bytes = _HASH_CHUNK if chunk_bytes is None else int(chunk_bytes)
    sizes = {p: p.stat().st_size for p in _cache_files(folder)}
    pieces = [(p, o) for p, size in sizes.items() for o in range(0, max(size, 1), chunk_bytes)]
    threads = min(_hash_threads(), len(pieces))
    if threads > 1:
        with ThreadPoolExecutor(threads) as pool:
            digests = list(pool.map(lambda po: _piece_sha256(*po, chunk_bytes), pieces))
    else:
        digests = [_piece_sha256(p, o, chunk_bytes) for p, o in pieces]
    files: dict[str, Any] = {
        str(p.relative_to(folder)): {"size": size, "sha256": []} for p, size in sizes.items()
    }
    for (p, _), digest in zip(pieces, digests, strict=True):
        files[str(p.relative_to(folder))]["sha256"].append(digest)
    return {"format": _FORMAT, "chunk_bytes": chunk_bytes, "files": files}


def _verify(folder: Path) -> None:
    """Raise :class:`FeatureCacheError` unless every file of ``folder`` is as ``checksum.json``
    says (hashing every byte)."""
    checksum_file = folder / _CHECKSUM
    if not checksum_file.is_file():
        raise FeatureCacheError(
            f"{folder}: feature cache without {_CHECKSUM} (incomplete); delete the folder to "
            "recompute it"
        )
    try:
        stored = json.loads(checksum_file.read_text())
        if not isinstance(stored, dict):
            raise TypeError(type(stored).__name__)
        if "format" not in stored:  # format 1: {file: SHA-256 of the whole file}
            stored_files = stored
            found_files: dict[str, Any] = {
                str(p.relative_to(folder)): file_sha256(p) for p in _cache_files(folder)
            }
        elif stored["format"] == _FORMAT:
            stored_files = dict(stored["files"])
            found_files = _folder_checksums(folder, chunk_bytes=int(stored["chunk_bytes"]))["files"]
        else:
            raise ValueError(f"unknown format {stored['format']!r}")
    except (ValueError, KeyError, TypeError) as err:  # JSONDecodeError is a ValueError
        raise FeatureCacheError(
            f"{folder}: feature cache with a damaged {_CHECKSUM} ({err}); delete the folder to "
            "recompute it"
        ) from err
    if found_files != stored_files:
        keys = set(stored_files) | set(found_files)
        bad = sorted(k for k in keys if stored_files.get(k) != found_files.get(k))
        raise FeatureCacheError(
            f"{folder}: feature cache damaged (files differing from {_CHECKSUM}: {bad}); delete "
            "the folder to recompute it"
        )


def _load(
    folder: Path, demos: TensorDictBase, out_keys: list, *, verify: bool = True
) -> TensorDict:
    if verify:
        _verify(folder)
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
            written = True  # hashed just now: not hashed again
        except OSError:  # another process finished the same cache first
            if not folder.exists():
                raise
            shutil.rmtree(tmp, ignore_errors=True)
            written = False
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return _load(folder, demos, out_keys, verify=not written)

"""Read demonstration files written by :class:`~infogail_trl.data.DemoWriter`.

Three ways in, all filtered by key, mode and episode:

* :func:`load_demos`: every selected step of one or more files, as one TensorDict ``[N]``;
* :func:`iter_episodes`: one episode TensorDict ``[T]`` at a time (memory: one episode);
* :func:`~infogail_trl.data.demo_replay_buffer`: a TorchRL replay buffer, memmap-backed on demand.

Every loaded step carries ``"episode"`` (episode id) and ``"step"`` (index in its episode). A
file whose writer died yields all of its complete episodes and a :class:`DemoTruncatedWarning`
that says how many were lost; any other damage raises a
:class:`~infogail_trl.data.DemoFormatError` naming the file. Reading checks everything a file
offers (``docs/demo_format.md``, section 7): chunk CRCs, the data-section CRC, the summary
against the data, channel declarations (key against topic), each step's place (payload header
or sequence, and log time) and the episode sequence; in files this project wrote a CRC of 0 is
damage. Gaps in the episode indices of another program's file, or data no CRC covers, give a
:class:`~infogail_trl.data.DemoIntegrityWarning`.

One file is read by :class:`~infogail_trl.data.file_reader.FileReader`; a file's metadata and
summary are :func:`~infogail_trl.data.info.read_demo_metadata` and
:func:`~infogail_trl.data.info.demo_info`.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict

from infogail_trl.data import format as fmt
from infogail_trl.data.errors import DemoCorruptError, DemoSchemaError, DemoTruncatedWarning
from infogail_trl.data.file_reader import (
    FileReader,
    KeySpec,
    OnTruncated,
    RawEpisode,
    assemble_tensordict,
    check_on_truncated,
    fill_buffer,
)
from infogail_trl.data.info import DemoInfo, demo_info, read_demo_metadata

# DemoTruncatedWarning (errors), KeySpec, OnTruncated (file_reader), DemoInfo, demo_info and
# read_demo_metadata (info) live elsewhere; they are re-exported for imports from this module.
__all__ = [
    "DemoInfo",
    "DemoTruncatedWarning",
    "KeySpec",
    "OnTruncated",
    "count_demo_steps",
    "demo_info",
    "iter_episodes",
    "load_demos",
    "read_demo_metadata",
    "resolve_demo_paths",
]

PathsLike = str | os.PathLike[str] | Iterable[str | os.PathLike[str]]
KeyLike = str | tuple[str, ...]


# ---------------------------------------------------------------------- selection
def resolve_demo_paths(paths_or_glob: PathsLike) -> list[Path]:
    """Files named by a path, a glob pattern, a directory (its ``*.mcap``) or a list of those.

    Example:
        >>> from infogail_trl.data import resolve_demo_paths
        >>> resolve_demo_paths([])
        []
    """
    items = [paths_or_glob] if isinstance(paths_or_glob, str | os.PathLike) else list(paths_or_glob)
    out: list[Path] = []
    for item in items:
        text = os.path.expanduser(os.fspath(item))
        if isinstance(item, str) and any(c in text for c in "*?["):
            matches = sorted(glob.glob(text, recursive=True))
            if not matches:
                raise FileNotFoundError(f"no demonstration file matches {text!r}")
            out.extend(Path(m) for m in matches)
        elif os.path.isdir(text):
            matches = sorted(Path(text).glob("*.mcap"))
            if not matches:
                raise FileNotFoundError(f"no *.mcap file in directory {text!r}")
            out.extend(matches)
        elif os.path.exists(text):
            out.append(Path(text))
        else:
            raise FileNotFoundError(f"demonstration file {text!r} does not exist")
    return out


def _normalize_keys(keys: Sequence[KeyLike] | KeyLike | None) -> list[tuple[str, ...]] | None:
    if keys is None:
        return None
    if isinstance(keys, str) or (isinstance(keys, tuple) and all(isinstance(k, str) for k in keys)):
        keys = [keys]  # type: ignore[list-item]
    out = []
    for key in keys:  # type: ignore[union-attr]
        k = fmt.normalize_key(key)
        if len(k) == 1 and k[0] in fmt.RESERVED_KEYS:
            continue  # added to every load anyway
        out.append(k)
    return out


def _mode_filter(
    modes: Iterable[int | str] | None, path: str, mode_names: Sequence[str] | None
) -> set[int] | None:
    if modes is None:
        return None
    if isinstance(modes, int | str):
        modes = [modes]
    out: set[int] = set()
    for m in modes:
        if isinstance(m, str):
            if not mode_names or m not in mode_names:
                raise ValueError(
                    f"{path}: mode {m!r} is not one of the file's mode_names {mode_names}"
                )
            out.add(list(mode_names).index(m))
        elif isinstance(m, int) and not isinstance(m, bool):
            out.add(int(m))
        else:
            raise ValueError(f"modes must be ints (labels) or strings (names), got {m!r}")
    return out


def _episode_filter(episodes: Iterable[int] | None) -> set[int] | None:
    if episodes is None:
        return None
    if isinstance(episodes, int):
        episodes = [episodes]
    out = set()
    for e in episodes:
        if not isinstance(e, int | np.integer) or isinstance(e, bool):
            raise ValueError(f"episodes must be ints, got {e!r}")
        out.add(int(e))
    return out


def _iter_raw(
    paths_or_glob: PathsLike,
    *,
    keys: Sequence[KeyLike] | KeyLike | None,
    modes: Iterable[int | str] | None,
    episodes: Iterable[int] | None,
    on_truncated: OnTruncated,
    scope: Literal["data", "count"] = "data",
) -> Iterator[tuple[FileReader, RawEpisode, int]]:
    """(file reader, raw episode, global episode id) for every selected episode."""
    check_on_truncated(on_truncated)
    requested = _normalize_keys(keys)
    wanted_episodes = _episode_filter(episodes)
    offset = 0
    for path in resolve_demo_paths(paths_or_glob):
        reader = FileReader(path, scope=scope, keys=requested, on_truncated=on_truncated)
        try:
            wanted_modes = _mode_filter(modes, reader.path, reader.metadata.get("mode_names"))
        except BaseException:
            reader.close()
            raise
        base = offset

        def select(
            index: int, mode: int | None, _name: str | None, base=base, wanted_modes=wanted_modes
        ) -> bool:
            if wanted_episodes is not None and base + index not in wanted_episodes:
                return False
            return wanted_modes is None or mode in wanted_modes

        for raw in reader.episodes(select):
            yield reader, raw, base + raw.index
        offset = base + reader.max_index + 1


# ---------------------------------------------------------------------- public API
def iter_episodes(
    paths_or_glob: PathsLike,
    *,
    keys: Sequence[KeyLike] | KeyLike | None = None,
    modes: Iterable[int | str] | None = None,
    episodes: Iterable[int] | None = None,
    on_truncated: OnTruncated = "warn",
) -> Iterator[TensorDict]:
    """Stream the selected episodes, one TensorDict ``[T]`` at a time.

    Args:
        paths_or_glob: a file, a glob pattern, a directory, or a list of them (read in order).
        keys: keys (or sub-trees, e.g. ``"next"``) to load; all by default. ``"episode"`` and
            ``"step"`` are always added.
        modes: keep the episodes of these mode labels (ints) or mode names (strings).
        episodes: keep these episode ids. An id is the episode's index in its file plus the
            number of episode slots of the files before it (so ids are unique across files).
        on_truncated: a file without footer (its writer died): ``"warn"`` (default) yields its
            complete episodes and warns how many were lost, ``"raise"`` raises
            :class:`DemoTruncatedError` before reading, ``"ignore"`` reads silently.

    Example:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.data import DemoWriter, iter_episodes
        >>> path = tempfile.mkdtemp() + "/demo.mcap"
        >>> with DemoWriter(path) as w:
        ...     for n in (3, 4):
        ...         _ = w.write_episode(TensorDict(action=torch.zeros(n, 2), batch_size=[n]))
        >>> [(ep.batch_size, ep["episode"][0].item()) for ep in iter_episodes(path)]
        [(torch.Size([3]), 0), (torch.Size([4]), 1)]
    """
    for reader, raw, episode_id in _iter_raw(
        paths_or_glob, keys=keys, modes=modes, episodes=episodes, on_truncated=on_truncated
    ):
        channels = reader.collected
        specs = reader.collected_specs
        n = raw.length
        buffers = [np.empty(n * spec.nbytes, dtype=np.uint8) for spec in specs]
        hwc = [c in reader.hwc for c in channels]
        for spec, buf, c, h in zip(specs, buffers, channels, hwc, strict=True):
            fill_buffer(spec, buf, 0, raw.payloads.get(c, []), src_hwc=h, dst_hwc=h)
        raw.payloads.clear()
        yield assemble_tensordict(
            reader.path,
            specs,
            buffers,
            n,
            torch.full((n,), episode_id, dtype=torch.int64),
            torch.arange(n, dtype=torch.int64),
            hwc,
        )


def load_demos(
    paths_or_glob: PathsLike,
    *,
    keys: Sequence[KeyLike] | KeyLike | None = None,
    modes: Iterable[int | str] | None = None,
    episodes: Iterable[int] | None = None,
    on_truncated: OnTruncated = "warn",
) -> TensorDict:
    """Load the selected steps of one or more files as one TensorDict of shape ``[N]``.

    The arguments are those of :func:`iter_episodes`. Steps keep their file order; every step
    has ``"episode"`` (its episode id) and ``"step"`` (its index within the episode). Several
    files must store the same keys, dtypes and shapes.

    A CHW image key of a version-2 file (stored as ``foxglove.RawImage`` rows, HWC) comes back
    with its declared shape ``[N, C, H, W]`` as a channels_last view of the rows (copying them
    without transposing is several times faster): not contiguous, so ``.reshape`` or
    ``.contiguous()`` before ``.view``. The same holds for :func:`iter_episodes`.

    Example:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.data import DemoWriter, load_demos
        >>> path = tempfile.mkdtemp() + "/demo.mcap"
        >>> with DemoWriter(path, metadata={"mode_names": ["left", "right"]}) as w:
        ...     for mode in (0, 1, 0):
        ...         td = TensorDict(observation=torch.full((2, 3), float(mode)),
        ...                         mode=torch.full((2,), mode), batch_size=[2])
        ...         _ = w.write_episode(td)
        >>> demos = load_demos(path, modes=["left"], keys=["observation"])
        >>> sorted(demos.keys()), demos["episode"].tolist(), demos["step"].tolist()
        (['episode', 'observation', 'step'], [0, 0, 2, 2], [0, 1, 0, 1])
    """
    check_on_truncated(on_truncated)
    files = resolve_demo_paths(paths_or_glob)
    # Count first (episode records only: cheap), then fill buffers of exactly that size.
    total = count_demo_steps(
        files,
        modes=modes,
        episodes=episodes,
        on_truncated="raise" if on_truncated == "raise" else "ignore",
    )
    specs: list[KeySpec] | None = None
    first_path = ""
    dest: list[np.ndarray] = []
    dest_hwc: list[bool] = []  # layout of each key's buffer: that of the first file
    episode_ids = np.empty(total, dtype=np.int64)
    steps = np.empty(total, dtype=np.int64)
    filled = 0
    for reader, raw, episode_id in _iter_raw(
        files, keys=keys, modes=modes, episodes=episodes, on_truncated=on_truncated
    ):
        channels = reader.collected
        file_specs = reader.collected_specs
        if specs is None:
            specs, first_path = file_specs, reader.path
            dest = [np.empty(total * spec.nbytes, dtype=np.uint8) for spec in specs]
            dest_hwc = [c in reader.hwc for c in channels]
        elif file_specs != specs:
            raise DemoSchemaError(reader.path, _spec_difference(specs, file_specs, first_path))
        n = raw.length
        if filled + n > total:
            raise DemoCorruptError(reader.path, "more steps than counted: did the file change?")
        for spec, buf, c, h in zip(specs, dest, channels, dest_hwc, strict=True):
            fill_buffer(
                spec, buf, filled, raw.payloads.get(c, []), src_hwc=c in reader.hwc, dst_hwc=h
            )
        raw.payloads.clear()
        episode_ids[filled : filled + n] = episode_id
        steps[filled : filled + n] = np.arange(n)
        filled += n
    if filled != total:
        raise DemoCorruptError(
            first_path or str(files[0]),
            f"counted {total} steps but read {filled}: did a file change while loading?",
        )
    if specs is None:  # nothing selected: an empty TensorDict with the stored keys
        specs = _empty_specs(files, keys)
        dest = [np.empty(0, dtype=np.uint8) for _ in specs]
    return assemble_tensordict(
        first_path,
        specs,
        dest,
        total,
        torch.from_numpy(episode_ids),
        torch.from_numpy(steps),
        dest_hwc,
    )


def _empty_specs(files: list[Path], keys) -> list[KeySpec]:
    requested = _normalize_keys(keys)
    for path in files:
        reader = FileReader(path, scope="count", keys=requested, on_truncated="ignore")
        for _ in reader.episodes(lambda *a: False):
            pass
        if reader.keyspecs:
            return reader.collected_specs
    return []


def _spec_difference(a: list[KeySpec], b: list[KeySpec], first: str) -> str:
    da = {s.key: (s.dtype, list(s.shape)) for s in a}
    db = {s.key: (s.dtype, list(s.shape)) for s in b}
    parts = []
    for key in sorted(set(da) | set(db)):
        if da.get(key) != db.get(key):
            parts.append(f"{'/'.join(key)}: {da.get(key)} in {first}, {db.get(key)} here")
    return "stores different keys than the files before it: " + "; ".join(parts)


def count_demo_steps(
    paths_or_glob: PathsLike,
    *,
    modes: Iterable[int | str] | None = None,
    episodes: Iterable[int] | None = None,
    on_truncated: OnTruncated = "ignore",
) -> int:
    """Number of steps :func:`load_demos` would return with these filters (fast: episode
    records only)."""
    return sum(
        raw.length
        for _, raw, _ in _iter_raw(
            paths_or_glob,
            keys=None,
            modes=modes,
            episodes=episodes,
            on_truncated=on_truncated,
            scope="count",
        )
    )

"""Expert demonstrations as a TorchRL replay buffer, filled episode by episode from MCAP files."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from typing import Literal

import torch
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    RandomSampler,
    TensorDictReplayBuffer,
)
from torchrl.data.replay_buffers.samplers import Sampler

from infogail_trl.data.errors import DemoCorruptError
from infogail_trl.data.reader import (
    KeyLike,
    OnTruncated,
    PathsLike,
    count_demo_steps,
    iter_episodes,
    resolve_demo_paths,
)

__all__ = ["demo_replay_buffer"]


def demo_replay_buffer(
    paths_or_glob: PathsLike,
    *,
    batch_size: int | None = None,
    keys: Sequence[KeyLike] | KeyLike | None = None,
    modes: Iterable[int | str] | None = None,
    episodes: Iterable[int] | None = None,
    storage: Literal["memory", "memmap"] = "memory",
    scratch_dir: str | os.PathLike[str] | None = None,
    sampler: Sampler | None = None,
    transform: Callable | None = None,
    prefetch: int | None = None,
    generator: torch.Generator | None = None,
    on_truncated: OnTruncated = "warn",
) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` holding the selected steps of demonstration files.

    The steps are counted first (episode records only), a storage of exactly that size is
    created, then it is filled one episode at a time from :func:`iter_episodes`, so a
    ``"memmap"`` buffer (``LazyMemmapStorage`` in ``scratch_dir``) can hold more than memory.

    Args:
        paths_or_glob: files, as for :func:`~infogail_trl.data.load_demos`.
        batch_size: default sample size.
        keys, modes, episodes, on_truncated: as for :func:`~infogail_trl.data.load_demos`.
        storage: ``"memory"`` (``LazyTensorStorage``) or ``"memmap"`` (``LazyMemmapStorage``).
        scratch_dir: folder of the memmap files (a temporary folder by default).
        sampler: the sampler (uniform ``RandomSampler`` by default).
        transform: a transform applied to sampled batches.
        prefetch: batches to prefetch in background threads.
        generator: the random generator of the sampler.

    Example:
        >>> import tempfile
        >>> from infogail_trl.data import demo_replay_buffer, ensure_circles_demos
        >>> path = ensure_circles_demos(tempfile.mkdtemp() + "/c.mcap", episodes_per_mode=1,
        ...                             horizon=8, speed=0.02, seed=0)
        >>> rb = demo_replay_buffer(path, batch_size=4, modes=[0, 2], storage="memmap")
        >>> len(rb), rb.sample()["observation"].shape
        (16, torch.Size([4, 10]))
    """
    if storage not in ("memory", "memmap"):
        raise ValueError(
            f"demo_replay_buffer: storage must be 'memory' or 'memmap', got {storage!r}"
        )
    if scratch_dir is not None and storage != "memmap":
        raise ValueError("demo_replay_buffer: scratch_dir is only used with storage='memmap'")
    files = resolve_demo_paths(paths_or_glob)
    if not files:
        raise ValueError("demo_replay_buffer: no demonstration files given")
    count_mode: OnTruncated = "raise" if on_truncated == "raise" else "ignore"
    n = count_demo_steps(files, modes=modes, episodes=episodes, on_truncated=count_mode)
    if n == 0:
        raise ValueError(
            f"demo_replay_buffer: no step matches modes={modes!r} episodes={episodes!r} in "
            f"{[str(f) for f in files]}"
        )
    if storage == "memmap":
        store = LazyMemmapStorage(n, scratch_dir=None if scratch_dir is None else str(scratch_dir))
    else:
        store = LazyTensorStorage(n)
    rb = TensorDictReplayBuffer(
        storage=store,
        sampler=sampler if sampler is not None else RandomSampler(),
        batch_size=batch_size,
        transform=transform,
        prefetch=prefetch,
        generator=generator,
    )
    filled = 0
    for episode in iter_episodes(
        files, keys=keys, modes=modes, episodes=episodes, on_truncated=on_truncated
    ):
        filled += episode.batch_size[0]
        if filled > n:
            break
        rb.extend(episode)
    if filled != n:
        raise DemoCorruptError(
            str(files[0]),
            f"counted {n} selected steps but read {filled}: did a file change while loading?",
        )
    return rb

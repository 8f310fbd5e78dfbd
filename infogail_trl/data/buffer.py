"""Expert demonstrations as a TorchRL replay buffer, filled episode by episode from MCAP files."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    RandomSampler,
    ReplayBuffer,
    TensorDictReplayBuffer,
)
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import TensorStorage

from infogail_trl.data.errors import DemoCorruptError
from infogail_trl.data.file_reader import OnTruncated
from infogail_trl.data.reader import (
    KeyLike,
    PathsLike,
    count_demo_steps,
    iter_episodes,
    resolve_demo_paths,
)

__all__ = ["STORAGES", "bytes_per_frame", "demo_replay_buffer", "make_storage", "stored_data"]

STORAGES = ("memory", "memmap")


def make_storage(
    max_size: int,
    *,
    storage: Literal["memory", "memmap"] = "memory",
    scratch_dir: str | os.PathLike[str] | None = None,
    device: torch.device | str | None = None,
) -> TensorStorage:
    """A replay-buffer storage of ``max_size`` elements: in memory on ``device``, or memmap.

    ``"memory"`` is a ``LazyTensorStorage`` on ``device`` (default CPU); ``"memmap"`` a
    ``LazyMemmapStorage`` in ``scratch_dir`` (a temporary folder, removed at exit, by default)
    which always lives on the CPU: move its samples to the device that reads them.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.data.buffer import make_storage
        >>> store = make_storage(8, storage="memmap")
        >>> _ = store.set(range(2), TensorDict(x=torch.ones(2, 3), batch_size=[2]))
        >>> type(store).__name__, store[0]["x"].tolist()
        ('LazyMemmapStorage', [1.0, 1.0, 1.0])
    """
    if storage not in STORAGES:
        raise ValueError(f"make_storage: storage must be one of {STORAGES}, got {storage!r}")
    if int(max_size) < 1:
        raise ValueError(f"make_storage: max_size must be >= 1, got {max_size}")
    if storage == "memmap":
        if device is not None and torch.device(device).type != "cpu":
            raise ValueError(
                f"make_storage: a memmap storage lives on the CPU, got device={device!r}"
            )
        return LazyMemmapStorage(
            int(max_size), scratch_dir=None if scratch_dir is None else str(scratch_dir)
        )
    if scratch_dir is not None:
        raise ValueError("make_storage: scratch_dir is only used with storage='memmap'")
    return LazyTensorStorage(int(max_size), device="cpu" if device is None else device)


def stored_data(buffer: ReplayBuffer) -> TensorDictBase:
    """The filled part of ``buffer``'s storage as one TensorDict (a view: memmap stays on disk).

    The ``"index"`` entry that a ``TensorDictReplayBuffer`` writes for itself is left out.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from infogail_trl.data.buffer import stored_data
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
        >>> _ = rb.extend(TensorDict(x=torch.arange(4.0), batch_size=[4]))
        >>> stored_data(rb)["x"].tolist()
        [0.0, 1.0, 2.0, 3.0]
    """
    storage = buffer.storage
    if not isinstance(storage, TensorStorage):
        raise TypeError(
            f"stored_data: the buffer's storage is a {type(storage).__name__}; expected a "
            "TensorStorage (LazyTensorStorage or LazyMemmapStorage)"
        )
    if len(buffer) == 0:
        raise ValueError("stored_data: the buffer is empty")
    data = storage[: len(storage)]
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"stored_data: the buffer stores {type(data).__name__}, not TensorDicts")
    return data.exclude("index")


def bytes_per_frame(data: TensorDictBase) -> int:
    """Bytes that one element (frame) of ``data`` takes, over all its leaves (nested included).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.data.buffer import bytes_per_frame
        >>> td = TensorDict({"obs": torch.zeros(4, 10), ("small", "frame"): torch.zeros(
        ...     4, 3, 5, 5, dtype=torch.uint8)}, batch_size=[4])
        >>> bytes_per_frame(td)  # 10 float32 + 75 uint8
        115
    """
    frames = max(data.batch_size.numel(), 1)
    total = sum(v.numel() * v.element_size() for v in data.values(True, True))
    return int(total // frames)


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
    if storage not in STORAGES:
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
    store = make_storage(n, storage=storage, scratch_dir=scratch_dir)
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

"""What a demonstration file holds: its metadata and a summary of its episodes, steps and keys.

:func:`read_demo_metadata` reads the file-level metadata; :func:`demo_info` counts a file's
episodes, steps, modes and keys (a :class:`DemoInfo`, what ``infogail-demos info`` and
``infogail-demos check`` print), reading only the episode records unless asked to verify every
chunk.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from infogail_trl.data.file_reader import FileReader, KeySpec, OnTruncated

__all__ = ["DemoInfo", "demo_info", "read_demo_metadata"]


def read_demo_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The file-level metadata of a demonstration file (decoded, checksum verified).

    Example:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.data import FORMAT_VERSION, DemoWriter, read_demo_metadata
        >>> path = tempfile.mkdtemp() + "/demo.mcap"
        >>> with DemoWriter(path, metadata={"env_id": "circles", "seed": 3}) as w:
        ...     _ = w.write_episode(TensorDict(action=torch.zeros(2, 2), batch_size=[2]))
        >>> meta = read_demo_metadata(path)
        >>> meta["env_id"], meta["seed"], meta["format_version"] == FORMAT_VERSION
        ('circles', 3, True)
    """
    reader = FileReader(path, scope="count", on_truncated="ignore")
    reader.close()
    return reader.metadata


@dataclass
class DemoInfo:
    """Summary of a demonstration file (see :func:`demo_info`)."""

    path: str
    file_size: int
    format_version: int
    metadata: dict[str, Any]
    compressions: list[str]
    episodes: int
    steps: int
    lengths: list[int]
    keys: dict[tuple[str, ...], KeySpec]
    image_keys: dict[tuple[str, ...], str]
    modes: dict[tuple[int | None, str | None], int]
    aborted: int
    truncated: bool
    truncation: str | None
    lost_episodes: int
    verified: bool

    @property
    def complete(self) -> bool:
        return not self.truncated


def demo_info(
    path: str | os.PathLike[str], *, verify: bool = False, on_truncated: OnTruncated = "ignore"
) -> DemoInfo:
    """Count a file's episodes, steps, modes and keys.

    By default only the small episode chunks are read (fast, even for pixel files); with
    ``verify=True`` every chunk is read and checked (CRCs, every step's place, the Foxglove
    image chunks, and the data-section CRC), so any damage raises a ``DemoFormatError``.

    Example:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.data import DemoWriter, demo_info
        >>> path = tempfile.mkdtemp() + "/demo.mcap"
        >>> with DemoWriter(path) as w:
        ...     _ = w.write_episode(TensorDict(action=torch.zeros(4, 2), batch_size=[4]))
        >>> info = demo_info(path, verify=True)
        >>> info.episodes, info.steps, info.keys[("action",)].shape
        (1, 4, (2,))
    """
    reader = FileReader(path, scope="all" if verify else "count", on_truncated=on_truncated)
    for _ in reader.episodes():
        pass
    state = reader.scan_state
    return DemoInfo(
        path=reader.path,
        file_size=state.size,
        format_version=reader.metadata["format_version"],
        metadata=reader.metadata,
        compressions=sorted(state.compressions),
        episodes=reader.complete_episodes,
        steps=reader.complete_steps,
        lengths=reader.lengths,
        keys=reader.keyspecs,
        image_keys=reader.image_keys,
        modes=dict(reader.modes),
        aborted=reader.aborted,
        truncated=state.truncated,
        truncation=reader.truncation,
        lost_episodes=reader.lost,
        verified=verify,
    )

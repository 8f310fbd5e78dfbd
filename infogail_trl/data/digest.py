"""What identifies the demonstrations a file holds: a digest of its messages, not its bytes.

Two recordings of the same episodes differ in their bytes when only the file-level metadata
differs (a recorder option added later, a version string); a cache keyed by the file's SHA-256
is then lost although the data it was computed from is the same. :func:`demo_content_sha256`
hashes every message (its channel's topic, schema name and encoding, its log time and its
bytes) in file order, and nothing else.
"""

from __future__ import annotations

import hashlib
import os
import struct
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from infogail_trl.data.errors import DemoCorruptError

__all__ = ["demo_content_sha256"]


def demo_content_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of the messages of an MCAP demonstration file (its metadata records left out).

    Example:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.data import DemoWriter, demo_content_sha256
        >>> folder = tempfile.mkdtemp()
        >>> episode = TensorDict(action=torch.arange(4.0).reshape(2, 2), batch_size=[2])
        >>> for name, seed in (("a", 1), ("b", 2)):
        ...     with DemoWriter(f"{folder}/{name}.mcap", metadata={"seed": seed}) as w:
        ...         _ = w.write_episode(episode)
        >>> demo_content_sha256(f"{folder}/a.mcap") == demo_content_sha256(f"{folder}/b.mcap")
        True
    """
    path = Path(path)
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
                head = "\0".join(
                    (channel.topic, channel.message_encoding, schema.name if schema else "")
                )
                digest.update(head.encode())
                digest.update(struct.pack("<QQ", message.log_time, len(message.data)))
                digest.update(message.data)
    except (McapError, struct.error, EOFError, ValueError) as err:
        raise DemoCorruptError(path, f"cannot read its messages to digest them: {err}") from err
    return digest.hexdigest()

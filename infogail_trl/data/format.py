"""Constants and small codecs of the demonstration format (``docs/demo_format.md``).

Everything the writer and the reader must agree on lives here: the format version, topic names,
encodings, the tensor payload header, the dtype table, the metadata codec and the JSON schemas.

Example:
    >>> from infogail_trl.data.format import FORMAT_VERSION, key_to_topic, dtype_name
    >>> FORMAT_VERSION, key_to_topic(("next", "observation"))
    (2, '/infogail/data/next/observation')
    >>> import torch
    >>> dtype_name(torch.bfloat16)
    'bfloat16'
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

__all__ = [
    "DTYPES",
    "EPISODE_SCHEMA",
    "EPISODE_TOPIC",
    "FORMAT_VERSION",
    "FOXGLOVE_RAW_IMAGE_SCHEMA",
    "IMAGE_PREFIX",
    "METADATA_NAME",
    "PAYLOAD_HEADER",
    "READABLE_VERSIONS",
    "TENSOR_ENCODING",
    "TENSOR_PREFIX",
    "TENSOR_SCHEMA_ENCODING",
    "TENSOR_SCHEMA_NAME",
    "decode_metadata",
    "dtype_name",
    "encode_metadata",
    "key_to_topic",
    "metadata_checksum",
    "normalize_key",
    "tensor_schema",
]

#: Version of the layout described in ``docs/demo_format.md`` that the writer writes by default.
FORMAT_VERSION = 2

#: Versions this package reads and writes (``DemoWriter(format_version=...)``); others are refused.
READABLE_VERSIONS = (1, 2)

#: Name of the MCAP metadata record that holds the file-level metadata.
METADATA_NAME = "infogail.demo"

#: The episode channel: JSON records ``start`` / ``end`` / ``abort``.
EPISODE_TOPIC = "/infogail/episode"
EPISODE_SCHEMA_NAME = "infogail.EpisodeEvent"

#: Tensor channels: one per TensorDict leaf key, topic ``/infogail/data/<key path>``.
TENSOR_PREFIX = "/infogail/data/"
TENSOR_ENCODING = "x-infogail-tensor"
TENSOR_SCHEMA_NAME = "infogail.Tensor"
TENSOR_SCHEMA_ENCODING = "x-infogail-tensor-spec"

#: Foxglove view of image keys: topic ``/infogail/image/<key path>``, ``foxglove.RawImage``.
IMAGE_PREFIX = "/infogail/image/"
FOXGLOVE_RAW_IMAGE_NAME = "foxglove.RawImage"

#: Every tensor message starts with (episode, step), both little-endian uint64.
PAYLOAD_HEADER = struct.Struct("<QQ")

#: Top-level keys the reader adds to what it loads; a file may not store them.
RESERVED_KEYS = ("episode", "step")

# dtype name -> (torch dtype, numpy dtype of the same bytes, little-endian). bfloat16 has no numpy
# dtype: its bytes travel as uint16 and are viewed back as bfloat16.
DTYPES: dict[str, tuple[torch.dtype, np.dtype]] = {
    "bool": (torch.bool, np.dtype("|b1")),
    "uint8": (torch.uint8, np.dtype("|u1")),
    "int8": (torch.int8, np.dtype("|i1")),
    "int16": (torch.int16, np.dtype("<i2")),
    "uint16": (torch.uint16, np.dtype("<u2")),
    "int32": (torch.int32, np.dtype("<i4")),
    "uint32": (torch.uint32, np.dtype("<u4")),
    "int64": (torch.int64, np.dtype("<i8")),
    "uint64": (torch.uint64, np.dtype("<u8")),
    "float16": (torch.float16, np.dtype("<f2")),
    "bfloat16": (torch.bfloat16, np.dtype("<u2")),
    "float32": (torch.float32, np.dtype("<f4")),
    "float64": (torch.float64, np.dtype("<f8")),
    "complex64": (torch.complex64, np.dtype("<c8")),
    "complex128": (torch.complex128, np.dtype("<c16")),
}
_NAME_OF_DTYPE = {torch_dtype: name for name, (torch_dtype, _) in DTYPES.items()}


def dtype_name(dtype: torch.dtype) -> str:
    """The format's name of a torch dtype (``ValueError`` for one the format cannot store)."""
    try:
        return _NAME_OF_DTYPE[dtype]
    except KeyError:
        raise ValueError(
            f"dtype {dtype} cannot be stored; supported: {', '.join(DTYPES)}"
        ) from None


def normalize_key(key: str | tuple[str, ...]) -> tuple[str, ...]:
    """A NestedKey as a tuple of non-empty strings without ``/`` (``ValueError`` otherwise)."""
    parts = (key,) if isinstance(key, str) else tuple(key)
    if not parts or not all(isinstance(p, str) and p and "/" not in p for p in parts):
        raise ValueError(
            f"key {key!r}: every part must be a non-empty string without '/' "
            "(the parts become the MCAP topic path)"
        )
    return parts


def key_to_topic(key: tuple[str, ...], prefix: str = TENSOR_PREFIX) -> str:
    """The topic of a key: ``prefix`` + the key's parts joined with ``/``."""
    return prefix + "/".join(key)


def tensor_schema(dtype: str, shape: tuple[int, ...]) -> bytes:
    """The schema data of a tensor channel: canonical JSON of its layout."""
    return json.dumps(
        {
            "byte_order": "little",
            "dtype": dtype,
            "header": ["episode:uint64", "step:uint64"],
            "order": "C",
            "shape": list(shape),
        },
        sort_keys=True,
        separators=(",", ":"),
    ).encode()


def metadata_checksum(entries: Mapping[str, str]) -> str:
    """CRC-32 (8 hex digits) of the entries other than ``crc32``, in sorted key order."""
    crc = 0
    for k in sorted(entries):
        if k != "crc32":
            crc = zlib.crc32(f"{k}\0{entries[k]}\0".encode(), crc)
    return f"{crc:08x}"


def encode_metadata(values: Mapping[str, Any]) -> dict[str, str]:
    """File-level metadata as MCAP string entries: each value JSON-encoded, plus ``crc32``."""
    entries: dict[str, str] = {}
    for k, v in values.items():
        if not isinstance(k, str) or not k or k == "crc32":
            raise ValueError(f"metadata key {k!r}: must be a non-empty string other than 'crc32'")
        try:
            entries[k] = json.dumps(v, sort_keys=True, separators=(",", ":"), allow_nan=False)
        except (TypeError, ValueError) as err:
            raise ValueError(f"metadata[{k!r}] = {v!r} is not JSON-serialisable: {err}") from None
    entries["crc32"] = metadata_checksum(entries)
    return entries


def decode_metadata(entries: Mapping[str, str]) -> dict[str, Any]:
    """Inverse of :func:`encode_metadata` (raises ``ValueError`` on a bad entry or checksum)."""
    if "crc32" not in entries:
        raise ValueError("the metadata record has no 'crc32' entry")
    expected = metadata_checksum(entries)
    if entries["crc32"] != expected:
        raise ValueError(
            f"metadata checksum mismatch (stored {entries['crc32']!r}, computed {expected!r})"
        )
    out: dict[str, Any] = {}
    for k, v in entries.items():
        if k == "crc32":
            continue
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError as err:
            raise ValueError(f"metadata entry {k!r} is not JSON: {err}") from None
    return out


EPISODE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": EPISODE_SCHEMA_NAME,
    "description": "Episode boundary of an infogail-trl demonstration file (docs/demo_format.md)",
    "type": "object",
    "properties": {
        "event": {"type": "string", "enum": ["start", "end", "abort"]},
        "episode": {"type": "integer", "minimum": 0, "description": "episode index in the file"},
        "length": {
            "type": "integer",
            "minimum": 0,
            "description": "end: steps in the episode; abort: steps written before the abort",
        },
        "mode": {"type": ["integer", "null"], "description": "expert mode label, if any"},
        "mode_name": {"type": ["string", "null"], "description": "metadata mode_names[mode]"},
        "reason": {"type": "string", "description": "abort only: why"},
    },
    "required": ["event", "episode"],
}

FOXGLOVE_RAW_IMAGE_SCHEMA: dict[str, Any] = {
    "title": FOXGLOVE_RAW_IMAGE_NAME,
    "description": "A raw image",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "description": "Timestamp of image",
        },
        "frame_id": {"type": "string", "description": "Frame of reference for the image."},
        "width": {"type": "integer", "minimum": 0, "description": "Image width in pixels"},
        "height": {"type": "integer", "minimum": 0, "description": "Image height in pixels"},
        "encoding": {"type": "string", "description": "Encoding of the raw image data"},
        "step": {"type": "integer", "minimum": 0, "description": "Byte length of a single row"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Raw image data"},
    },
}

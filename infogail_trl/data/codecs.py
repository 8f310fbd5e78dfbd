"""Message codecs of demonstration format version 2 (``docs/demo_format.md``, section 3).

Every data channel of a version-2 file is protobuf with its descriptor in the file, so generic
MCAP tools (``mcap-protobuf-support``, Foxglove) decode and plot it:

* tensors are ``infogail.Tensor`` messages: the step's values in *one* packed fixed-width field
  chosen by the dtype (``f32``, ``f64``, ``i32``, ``i64``, ``u32``, ``u64``, ``bools``, ``u8``),
  plus ``episode``, ``step``, ``dtype`` and ``shape``;
* images are ``foxglove.RawImage`` messages, the only copy of the frame.

This module writes and parses the protobuf wire format itself (numpy on the packed field), so the
round trip is bit-exact (NaN payloads, -0.0, float16/bfloat16 bits) and fast; the descriptors
make the very same bytes readable by any protobuf decoder.

Example:
    >>> import numpy as np
    >>> from infogail_trl.data import codecs
    >>> enc = codecs.TensorEncoder("float32", (2,))
    >>> data = enc.message(3, 7, enc.wire_values(np.array([[1.5, -0.0]], np.float32))[0])
    >>> codecs.parse_tensor(data, "float32", (2,))
    (array([ 1.5, -0. ], dtype=float32), 3, 7)
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from google.protobuf import descriptor_pb2

from infogail_trl.data import format as fmt

__all__ = [
    "CodecPayloadError",
    "CodecSchemaError",
    "ChannelCodec",
    "IMAGE_SCHEMA_NAME",
    "PROTOBUF",
    "TENSOR_SCHEMA_NAME",
    "TensorEncoder",
    "ImageEncoder",
    "check_schema",
    "decode_message",
    "image_schema_data",
    "is_v2_channel",
    "numpy_dtype",
    "parse_tensor",
    "tensor_schema_data",
    "tensor_to_numpy",
    "to_tensor",
    "value_field",
]

PROTOBUF = "protobuf"
TENSOR_SCHEMA_NAME = "infogail.Tensor"
IMAGE_SCHEMA_NAME = "foxglove.RawImage"
LAYOUTS = ("CHW", "HWC", "HW")


class CodecSchemaError(ValueError):
    """A channel's declarations (schema, metadata) are not those of a version-2 data channel."""


class CodecPayloadError(ValueError):
    """A message is malformed or disagrees with its channel's declarations."""


# ---------------------------------------------------------------------------- dtype -> field
# dtype name -> (field number, field name, protobuf type, wire numpy dtype, values per element)
_F = descriptor_pb2.FieldDescriptorProto
_VALUE_FIELDS: dict[str, tuple[int, str, int, np.dtype, int]] = {}
for _names, _num, _field, _type, _wire in (
    (("float32", "float16", "bfloat16", "complex64"), 5, "f32", _F.TYPE_FLOAT, "<f4"),
    (("float64", "complex128"), 6, "f64", _F.TYPE_DOUBLE, "<f8"),
    (("int8", "int16", "int32"), 7, "i32", _F.TYPE_SFIXED32, "<i4"),
    (("int64",), 8, "i64", _F.TYPE_SFIXED64, "<i8"),
    (("uint16", "uint32"), 9, "u32", _F.TYPE_FIXED32, "<u4"),
    (("uint64",), 10, "u64", _F.TYPE_FIXED64, "<u8"),
    (("bool",), 11, "bools", _F.TYPE_BOOL, "|u1"),
    (("uint8",), 12, "u8", _F.TYPE_BYTES, "|u1"),
):
    for _name in _names:
        _VALUE_FIELDS[_name] = (
            _num,
            _field,
            _type,
            np.dtype(_wire),
            2 if "complex" in _name else 1,
        )
del _names, _num, _field, _type, _wire, _name


def value_field(dtype: str) -> str:
    """Name of the ``infogail.Tensor`` field that holds values of ``dtype`` (for plotting).

    Example:
        >>> value_field("float32"), value_field("bfloat16"), value_field("int64")
        ('f32', 'f32', 'i64')
    """
    try:
        return _VALUE_FIELDS[dtype][1]
    except KeyError:
        raise CodecSchemaError(
            f"dtype {dtype!r} is not storable; supported: {', '.join(fmt.DTYPES)}"
        ) from None


def numpy_dtype(dtype: str) -> np.dtype:
    """The numpy dtype of decoded arrays of ``dtype`` (bfloat16: its uint16 bits).

    Example:
        >>> numpy_dtype("bfloat16"), numpy_dtype("float32")
        (dtype('uint16'), dtype('float32'))
    """
    try:
        return fmt.DTYPES[dtype][1]
    except KeyError:
        raise CodecSchemaError(
            f"dtype {dtype!r} is not storable; supported: {', '.join(fmt.DTYPES)}"
        ) from None


def to_tensor(array: np.ndarray, dtype: str) -> torch.Tensor:
    """A decoded array as a torch tensor of ``dtype`` (shares memory when it can).

    Example:
        >>> to_tensor(np.array([0x3F80], np.uint16), "bfloat16")
        tensor([1.], dtype=torch.bfloat16)
    """
    torch_dtype = fmt.DTYPES[dtype][0]
    array = np.asarray(array)
    if not array.flags.writeable:
        array = array.copy()
    tensor = torch.from_numpy(array)
    return tensor.view(torch_dtype) if dtype == "bfloat16" else tensor


def tensor_to_numpy(tensor: torch.Tensor) -> np.ndarray:
    """A tensor's values as a C-contiguous little-endian numpy array (bfloat16: uint16 bits).

    Example:
        >>> tensor_to_numpy(torch.tensor([1.0], dtype=torch.bfloat16))
        array([16256], dtype=uint16)
    """
    t = tensor.detach().to("cpu").resolve_conj().resolve_neg().contiguous()
    if t.dtype == torch.bfloat16:
        t = t.view(torch.uint16)
    a = t.numpy()
    if a.dtype.byteorder == ">" or (a.dtype.byteorder == "=" and sys.byteorder == "big"):
        a = a.astype(a.dtype.newbyteorder("<"))
    return a if a.flags.c_contiguous else a.copy(order="C")


def _half_to_float32(bits: np.ndarray) -> np.ndarray:
    """float16 bits (uint16) -> float32 values, exact; NaN payloads and signs kept bit for bit."""
    out = bits.view(np.float16).astype(np.float32)
    nan = (bits & 0x7C00) == 0x7C00
    nan &= (bits & 0x03FF) != 0
    if nan.any():
        b = bits[nan].astype(np.uint32)
        out.view(np.uint32)[nan] = ((b & 0x8000) << 16) | 0x7F800000 | ((b & 0x03FF) << 13)
    return out


def _float32_to_half(values: np.ndarray) -> np.ndarray | None:
    """Inverse of :func:`_half_to_float32` (uint16 bits), or None if a value is not a float16."""
    with np.errstate(over="ignore", invalid="ignore"):
        out = values.astype(np.float16).view(np.uint16)
    u = values.view(np.uint32)
    nan = (u & 0x7F800000) == 0x7F800000
    nan &= (u & 0x007FFFFF) != 0
    if nan.any():
        n = u[nan]
        if (n & 0x1FFF).any():
            return None
        out[nan] = (((n >> 16) & 0x8000) | 0x7C00 | ((n >> 13) & 0x03FF)).astype(np.uint16)
    if not np.array_equal(_half_to_float32(out).view(np.uint32), u):
        return None
    return out


def _to_wire(values: np.ndarray, dtype: str) -> np.ndarray:
    """Values (numpy dtype of ``dtype``) as the wire numpy dtype of their value field."""
    wire = _VALUE_FIELDS[dtype][3]
    if dtype == "bfloat16":
        return (values.astype(np.uint32) << 16).view(np.float32)
    if dtype == "float16":
        return _half_to_float32(values.view(np.uint16))
    if dtype in ("complex64", "complex128"):
        return values.view(wire)
    if dtype == "bool":
        return values.view(np.uint8)
    return values.astype(wire, copy=False)


def _from_wire(wire: np.ndarray, dtype: str) -> np.ndarray | None:
    """Inverse of :func:`_to_wire`, or None when a wire value is not a value of ``dtype``."""
    target = fmt.DTYPES[dtype][1]
    if dtype == "bfloat16":
        u = wire.view(np.uint32)
        return None if (u & 0xFFFF).any() else (u >> 16).astype(np.uint16)
    if dtype == "float16":
        half = _float32_to_half(wire)
        return None if half is None else half.view(np.float16)
    if dtype in ("complex64", "complex128"):
        return wire.view(target)
    if dtype == "bool":
        return wire.view(np.bool_) if (wire <= 1).all() else None
    if wire.dtype == target:
        return wire
    out = wire.astype(target)
    return out if np.array_equal(out, wire) else None


# ---------------------------------------------------------------------------- wire format
def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _key(field: int, wire_type: int) -> bytes:
    return _varint((field << 3) | wire_type)


def _len_field(field: int, payload: bytes) -> bytes:
    return _key(field, 2) + _varint(len(payload)) + payload


def _read_varint(data: bytes | memoryview, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= end:
            raise CodecPayloadError(f"varint runs past the end of the message (byte {pos})")
        b = data[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise CodecPayloadError(f"varint longer than 10 bytes at byte {pos}")


def _fields(data: bytes | memoryview, pos: int, end: int) -> dict[int, Any]:
    """Fields of a protobuf message: number -> int (varint, fixed) or (start, stop) (length)."""
    out: dict[int, Any] = {}
    while pos < end:
        key, pos = _read_varint(data, pos, end)
        field, wire_type = key >> 3, key & 7
        if field == 0:
            raise CodecPayloadError(f"field number 0 at byte {pos}")
        if wire_type == 0:
            value, pos = _read_varint(data, pos, end)
        elif wire_type == 2:
            n, pos = _read_varint(data, pos, end)
            if n > end - pos:
                raise CodecPayloadError(
                    f"field {field} declares {n} bytes, {end - pos} left in the message"
                )
            value, pos = (pos, pos + n), pos + n
        elif wire_type in (1, 5):
            n = 8 if wire_type == 1 else 4
            if n > end - pos:
                raise CodecPayloadError(f"field {field} runs past the end of the message")
            value, pos = int.from_bytes(data[pos : pos + n], "little"), pos + n
        else:
            raise CodecPayloadError(f"field {field} has unsupported wire type {wire_type}")
        if field in out:
            raise CodecPayloadError(f"field {field} appears twice")
        out[field] = (wire_type, value)
    return out


def _expect(fields: dict[int, Any], field: int, wire_type: int, name: str) -> Any:
    try:
        got_type, value = fields.pop(field)
    except KeyError:
        raise CodecPayloadError(f"field {field} ({name}) is missing") from None
    if got_type != wire_type:
        raise CodecPayloadError(
            f"field {field} ({name}) has wire type {got_type}, expected {wire_type}"
        )
    return value


# ---------------------------------------------------------------------------- schemas
def _tensor_file() -> descriptor_pb2.FileDescriptorProto:
    f = descriptor_pb2.FileDescriptorProto(
        name="infogail/Tensor.proto", package="infogail", syntax="proto3"
    )
    msg = f.message_type.add(name="Tensor")
    label = _F.LABEL_OPTIONAL
    for number, name in ((1, "episode"), (2, "step")):
        msg.oneof_decl.add(name=f"_{name}")
        msg.field.add(
            name=name,
            number=number,
            type=_F.TYPE_UINT64,
            label=label,
            oneof_index=number - 1,
            proto3_optional=True,
            json_name=name,
        )
    msg.field.add(name="dtype", number=3, type=_F.TYPE_STRING, label=label, json_name="dtype")
    msg.field.add(
        name="shape", number=4, type=_F.TYPE_UINT32, label=_F.LABEL_REPEATED, json_name="shape"
    )
    seen: set[int] = set()
    for number, name, ptype, _wire, _per in _VALUE_FIELDS.values():
        if number not in seen:
            seen.add(number)
            repeated = ptype != _F.TYPE_BYTES
            msg.field.add(
                name=name,
                number=number,
                type=ptype,
                label=_F.LABEL_REPEATED if repeated else label,
                json_name=name,
            )
    return f


def tensor_schema_data() -> bytes:
    """The ``infogail.Tensor`` schema record data: a serialized ``FileDescriptorSet``.

    Example:
        >>> from google.protobuf import descriptor_pb2
        >>> fds = descriptor_pb2.FileDescriptorSet.FromString(tensor_schema_data())
        >>> [f.name for f in fds.file[0].message_type[0].field][:4]
        ['episode', 'step', 'dtype', 'shape']
    """
    return descriptor_pb2.FileDescriptorSet(file=[_tensor_file()]).SerializeToString()


def image_schema_data() -> bytes:
    """The ``foxglove.RawImage`` schema record data (from ``foxglove-schemas-protobuf``).

    Example:
        >>> from google.protobuf import descriptor_pb2
        >>> fds = descriptor_pb2.FileDescriptorSet.FromString(image_schema_data())
        >>> sorted(f.name for f in fds.file)
        ['foxglove/RawImage.proto', 'google/protobuf/timestamp.proto']
    """
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap_protobuf.schema import build_file_descriptor_set

    return build_file_descriptor_set(RawImage).SerializeToString()


def _message_fields(data: bytes, full_name: str) -> dict[int, tuple[str, int, int]]:
    """``number -> (name, type, label)`` of message ``full_name`` in a FileDescriptorSet."""
    try:
        files = descriptor_pb2.FileDescriptorSet.FromString(data).file
    except Exception as err:  # protobuf's DecodeError, or worse for garbage
        raise CodecSchemaError(
            f"the {full_name} schema is not a FileDescriptorSet: {err}"
        ) from None
    package, _, name = full_name.rpartition(".")
    found = [m for f in files if f.package == package for m in f.message_type if m.name == name]
    if len(found) != 1:
        raise CodecSchemaError(f"the schema defines {full_name} {len(found)} times")
    return {f.number: (f.name, f.type, f.label) for f in found[0].field}


_EXPECTED_FIELDS: dict[str, dict[int, tuple[str, int, int]]] = {}


def check_schema(full_name: str, data: bytes) -> None:
    """Check that a schema record's descriptor defines ``full_name`` as this format does.

    Compares the message's fields (number, name, type, label) with this version's
    ``infogail.Tensor`` or Foxglove's ``foxglove.RawImage`` (other descriptor details, such as
    JSON names or the files' order, may differ: a descriptor made by ``protoc`` from the
    ``.proto`` text in the spec passes). Raises :class:`CodecSchemaError` naming a difference.

    Example:
        >>> check_schema(TENSOR_SCHEMA_NAME, tensor_schema_data())
        >>> check_schema(IMAGE_SCHEMA_NAME, tensor_schema_data())
        Traceback (most recent call last):
        ...
        infogail_trl.data.codecs.CodecSchemaError: the schema defines foxglove.RawImage 0 times
    """
    expected = _EXPECTED_FIELDS.get(full_name)
    if expected is None:
        reference = {TENSOR_SCHEMA_NAME: tensor_schema_data, IMAGE_SCHEMA_NAME: image_schema_data}
        expected = _EXPECTED_FIELDS[full_name] = _message_fields(reference[full_name](), full_name)
    got = _message_fields(data, full_name)
    if got != expected:
        diff = sorted(set(got.items()) ^ set(expected.items()))
        raise CodecSchemaError(
            f"the {full_name} schema's fields differ from the format's: (number, (name, type, "
            f"label)) {diff}"
        )


# ---------------------------------------------------------------------------- tensors
class TensorEncoder:
    """Encodes the steps of one tensor channel as ``infogail.Tensor`` messages.

    Args:
        dtype: the format's dtype name (``format.DTYPES``).
        shape: the per-step shape.

    Example:
        >>> enc = TensorEncoder("int64", ())
        >>> wire = enc.wire_values(np.array([5, -1]))   # two steps of a scalar
        >>> parse_tensor(enc.message(0, 1, wire[1]), "int64", ())
        (array(-1), 0, 1)
    """

    def __init__(self, dtype: str, shape: tuple[int, ...]) -> None:
        value_field(dtype)  # raises for an unknown dtype
        number, _name, _type, wire, per = _VALUE_FIELDS[dtype]
        self.dtype, self.shape = dtype, tuple(int(s) for s in shape)
        self.count = int(np.prod(self.shape, dtype=np.int64)) * per
        self.nbytes = self.count * wire.itemsize
        packed_shape = b"".join(_varint(s) for s in self.shape)
        self._middle = (
            _len_field(3, dtype.encode())
            + _len_field(4, packed_shape)
            + _key(number, 2)
            + _varint(self.nbytes)
        )

    def wire_values(self, values: np.ndarray) -> np.ndarray:
        """Steps ``[T, *shape]`` (numpy dtype of the channel) as ``[T, nbytes]`` uint8 rows."""
        if values.dtype != numpy_dtype(self.dtype) or values.shape[1:] != self.shape:
            raise ValueError(
                f"TensorEncoder({self.dtype}, {list(self.shape)}): got {values.dtype} values of "
                f"shape {list(values.shape)}, expected {numpy_dtype(self.dtype)} [T, *shape]"
            )
        values = np.ascontiguousarray(values)
        wire = np.ascontiguousarray(_to_wire(values, self.dtype))
        return wire.reshape(len(values), -1).view(np.uint8).reshape(len(values), self.nbytes)

    def message(self, episode: int, step: int, wire_row: bytes | np.ndarray) -> bytes:
        """The message of one step: ``wire_row`` is one row of :meth:`wire_values`."""
        return b"".join((b"\x08", _varint(episode), b"\x10", _varint(step), self._middle, wire_row))


def parse_tensor(
    data: bytes | memoryview, dtype: str, shape: tuple[int, ...]
) -> tuple[np.ndarray, int, int]:
    """Decode an ``infogail.Tensor`` message: ``(values, episode, step)``, checked.

    The message must hold ``episode``, ``step``, ``dtype == dtype``, ``shape == shape`` (absent:
    ``[]``) and exactly the value field of ``dtype`` with ``prod(shape)`` values (absent: none)
    (else
    :class:`CodecPayloadError`). The values are a read-only view of ``data`` when they can be.
    """
    number, name, _type, wire, per = _VALUE_FIELDS[dtype]
    fields = _fields(data, 0, len(data))
    episode = _expect(fields, 1, 0, "episode")
    step = _expect(fields, 2, 0, "step")
    a, b = _expect(fields, 3, 2, "dtype")
    if bytes(data[a:b]) != dtype.encode():
        raise CodecPayloadError(
            f"message dtype {bytes(data[a:b])!r} differs from the channel's {dtype!r}"
        )
    a, b = _expect(fields, 4, 2, "shape") if 4 in fields else (0, 0)  # absent: []
    got_shape, pos = [], a
    while pos < b:
        s, pos = _read_varint(data, pos, b)
        got_shape.append(s)
    if tuple(got_shape) != tuple(shape):
        raise CodecPayloadError(
            f"message shape {got_shape} differs from the channel's {list(shape)}"
        )
    count = int(np.prod(shape, dtype=np.int64)) * per
    # no values: protobuf serializers omit the empty field
    a, b = _expect(fields, number, 2, name) if count or number in fields else (0, 0)
    if fields:
        raise CodecPayloadError(
            f"unexpected field(s) {sorted(fields)} in an infogail.Tensor of dtype {dtype}"
        )
    if b - a != count * wire.itemsize:
        raise CodecPayloadError(
            f"field {name} holds {b - a} bytes; dtype {dtype} shape {list(shape)} needs "
            f"{count * wire.itemsize}"
        )
    values = _from_wire(np.frombuffer(data, dtype=wire, count=count, offset=a), dtype)
    if values is None:
        raise CodecPayloadError(f"field {name} holds a value that is not a {dtype}")
    return values.reshape(shape), episode, step


# ---------------------------------------------------------------------------- images
def _image_geometry(shape: tuple[int, ...], layout: str) -> tuple[int, int, int]:
    """(height, width, channels) of a per-step image shape in ``layout``."""
    if layout == "HW" and len(shape) == 2:
        return shape[0], shape[1], 1
    if layout == "CHW" and len(shape) == 3 and shape[0] in (1, 3):
        return shape[1], shape[2], shape[0]
    if layout == "HWC" and len(shape) == 3 and shape[2] in (1, 3):
        return shape[0], shape[1], shape[2]
    raise CodecSchemaError(
        f"image shape {list(shape)} does not fit layout {layout!r} (CHW: [1|3, H, W], "
        "HWC: [H, W, 1|3], HW: [H, W])"
    )


class ImageEncoder:
    """Encodes frames of one uint8 image channel as ``foxglove.RawImage`` messages.

    Args:
        frame_id: the message's ``frame_id`` (the key path).
        shape: per-step shape; layout: ``"CHW"``, ``"HWC"`` or ``"HW"``.

    Example:
        >>> enc = ImageEncoder("pixels", (3, 2, 4), "CHW")
        >>> frames = np.arange(48, dtype=np.uint8).reshape(2, 3, 2, 4)
        >>> rows = enc.wire_values(frames)
        >>> codec = ChannelCodec("pixels", "uint8", (3, 2, 4), layout="CHW")
        >>> bool((codec.decode(enc.message(100_000_000, rows[1]))[0] == frames[1]).all())
        True
    """

    def __init__(self, frame_id: str, shape: tuple[int, ...], layout: str) -> None:
        self.shape, self.layout = tuple(int(s) for s in shape), layout
        height, width, channels = _image_geometry(self.shape, layout)
        self.nbytes = height * width * channels
        fixed32 = np.dtype("<u4")  # width, height and step are fixed32 in RawImage.proto
        self._middle = (
            _key(2, 5)
            + np.array(width, fixed32).tobytes()
            + _key(3, 5)
            + np.array(height, fixed32).tobytes()
            + _len_field(4, b"rgb8" if channels == 3 else b"mono8")
            + _key(5, 5)
            + np.array(width * channels, fixed32).tobytes()
        )
        self._data_key = _key(6, 2) + _varint(self.nbytes)
        self._tail = _len_field(7, frame_id.encode())

    def wire_values(self, frames: np.ndarray) -> np.ndarray:
        """Frames ``[T, *shape]`` uint8 as ``[T, H * W * C]`` rows in HWC order."""
        frames = np.asarray(frames, dtype=np.uint8)
        if self.layout == "CHW":
            frames = frames.transpose(0, 2, 3, 1)
        return np.ascontiguousarray(frames).reshape(len(frames), self.nbytes)

    def message(self, log_time: int, wire_row: bytes | np.ndarray) -> bytes:
        """The message of one frame at ``log_time`` (ns: the RawImage ``timestamp``)."""
        sec, nsec = divmod(int(log_time), 1_000_000_000)
        stamp = b"\x08" + _varint(sec) + b"\x10" + _varint(nsec)
        return b"".join((_len_field(1, stamp), self._middle, self._data_key, wire_row, self._tail))


def _parse_image(data: bytes | memoryview, shape: tuple[int, ...], layout: str) -> np.ndarray:
    height, width, channels = _image_geometry(shape, layout)
    fields = _fields(data, 0, len(data))
    for number in (1, 7):  # timestamp (readers use the MCAP log time), frame_id
        if number in fields:
            _expect(fields, number, 2, "timestamp" if number == 1 else "frame_id")
    got = tuple(
        _expect(fields, number, 5, name) if number in fields else 0  # absent: 0 (proto3)
        for number, name in ((2, "width"), (3, "height"), (5, "step"))
    )
    if got != (width, height, width * channels):
        raise CodecPayloadError(
            f"RawImage width, height, step {list(got)} differ from the channel's "
            f"{[width, height, width * channels]} (shape {list(shape)}, layout {layout})"
        )
    a, b = _expect(fields, 4, 2, "encoding")
    encoding = bytes(data[a:b])
    if encoding != (b"rgb8" if channels == 3 else b"mono8"):
        raise CodecPayloadError(f"RawImage encoding {encoding!r} for {channels} channel(s)")
    a, b = _expect(fields, 6, 2, "data")
    if fields:
        raise CodecPayloadError(f"unexpected field(s) {sorted(fields)} in a foxglove.RawImage")
    if b - a != height * width * channels:
        raise CodecPayloadError(
            f"RawImage data holds {b - a} bytes, expected {height * width * channels}"
        )
    hwc = np.frombuffer(data, dtype=np.uint8, count=b - a, offset=a)
    hwc = hwc.reshape(height, width, channels)
    if layout == "CHW":
        return hwc.transpose(2, 0, 1)
    return hwc[..., 0] if layout == "HW" else hwc


# ---------------------------------------------------------------------------- channels
def is_v2_channel(channel: Any) -> bool:
    """Whether an MCAP channel declares ``format_version`` 2 in its metadata."""
    return channel.metadata.get("format_version") == "2"


class ChannelCodec:
    """Decoder of one version-2 data channel, built once from its declarations.

    Args:
        key_path: the key's parts joined with ``/`` (``"next/observation"``) or a tuple.
        dtype, shape: the channel's declared dtype name and per-step shape.
        layout: ``"CHW"``/``"HWC"``/``"HW"`` for an image channel, ``None`` for a tensor.

    Example:
        >>> enc = TensorEncoder("bool", (3,))
        >>> msg = enc.message(2, 0, enc.wire_values(np.array([[True, False, True]]))[0])
        >>> ChannelCodec(("done",), "bool", (3,)).decode(msg)
        (array([ True, False,  True]), 2, 0)
    """

    def __init__(
        self,
        key: str | tuple[str, ...],
        dtype: str,
        shape: tuple[int, ...],
        *,
        layout: str | None = None,
    ) -> None:
        self.key = fmt.normalize_key(tuple(key.split("/")) if isinstance(key, str) else key)
        numpy_dtype(dtype)
        self.dtype, self.shape, self.layout = dtype, tuple(int(s) for s in shape), layout
        self.is_image = layout is not None
        if self.is_image:
            if layout not in LAYOUTS:
                raise CodecSchemaError(f"image layout {layout!r}, expected one of {LAYOUTS}")
            if dtype != "uint8":
                raise CodecSchemaError(f"image channel of dtype {dtype!r}, expected 'uint8'")
            _image_geometry(self.shape, layout)
            image = ImageEncoder("", self.shape, layout)
            self._constant, self._nbytes = image._middle + image._data_key, image.nbytes
        else:
            tensor = TensorEncoder(dtype, self.shape)
            self._constant, self._nbytes = tensor._middle, tensor.nbytes
            _number, _name, _type, self._wire, per = _VALUE_FIELDS[dtype]
            self._count = tensor.count

    def _fast(self, data: bytes | memoryview) -> tuple[np.ndarray, int | None, int | None] | None:
        """Decode a message laid out exactly as this package writes it, else None.

        The writer's layout is fixed but for the varints of episode/step (tensors) or the
        timestamp (images) and the trailing frame_id: compare the constant bytes, then
        ``frombuffer`` the values. Anything else goes to the general parser.
        """
        n, constant = len(data), self._constant
        if self.is_image:
            if n < 2 or data[0] != 0x0A:  # field 1 (timestamp), length-delimited
                return None
            size, pos = _read_varint(data, 1, n)
            pos += size
        else:
            if n < 4 or data[0] != 0x08:  # field 1 (episode), varint
                return None
            episode, pos = _read_varint(data, 1, n)
            if pos >= n or data[pos] != 0x10:  # field 2 (step), varint
                return None
            step, pos = _read_varint(data, pos + 1, n)
        start = pos + len(constant)
        if data[pos:start] != constant:
            return None
        end = start + self._nbytes
        if self.is_image:
            if end > n or (end < n and (data[end] != 0x3A or n - end > 128)):  # 7: frame_id
                return None
            if end < n:
                size, pos = _read_varint(data, end + 1, n)
                if pos + size != n:
                    return None
            hwc = np.frombuffer(data, np.uint8, count=self._nbytes, offset=start)
            height, width, channels = _image_geometry(self.shape, self.layout)  # type: ignore
            hwc = hwc.reshape(height, width, channels)
            if self.layout == "CHW":
                return hwc.transpose(2, 0, 1), None, None
            return (hwc[..., 0] if self.layout == "HW" else hwc), None, None
        if end != n:
            return None
        wire = np.frombuffer(data, self._wire, count=self._count, offset=start)
        values = _from_wire(wire, self.dtype)
        if values is None:
            return None  # the general parser names the problem
        return values.reshape(self.shape), episode, step

    @classmethod
    def from_channel(cls, channel: Any, schema: Any) -> ChannelCodec:
        """The codec of an MCAP channel and its schema, after checking every declaration.

        Checks: message encoding and schema encoding ``protobuf``, schema name
        ``infogail.Tensor`` or ``foxglove.RawImage`` (then ``layout`` metadata), metadata
        ``format_version`` ``"2"``, ``key`` (JSON array) equal to the topic's path, ``dtype``,
        ``shape``. Raises :class:`CodecSchemaError` naming the topic and what differs.
        """
        topic = getattr(channel, "topic", "?")
        try:
            return cls._from_channel(channel, schema)
        except CodecSchemaError as err:
            raise CodecSchemaError(f"channel {topic!r}: {err}") from None

    @classmethod
    def _from_channel(cls, channel: Any, schema: Any) -> ChannelCodec:
        meta: Mapping[str, str] = channel.metadata
        if channel.message_encoding != PROTOBUF:
            raise CodecSchemaError(
                f"message encoding {channel.message_encoding!r}, expected {PROTOBUF!r}"
            )
        if schema is None or schema.encoding != PROTOBUF:
            got = None if schema is None else schema.encoding
            raise CodecSchemaError(f"schema encoding {got!r}, expected {PROTOBUF!r}")
        if meta.get("format_version") != "2":
            raise CodecSchemaError(
                f"metadata format_version {meta.get('format_version')!r}, expected '2'"
            )
        for name in ("key", "dtype", "shape"):
            if name not in meta:
                raise CodecSchemaError(f"metadata has no {name!r} entry")
        try:
            key = json.loads(meta["key"])
            shape = json.loads(meta["shape"])
        except json.JSONDecodeError as err:
            raise CodecSchemaError(f"metadata key/shape is not JSON: {err}") from None
        if not isinstance(key, list) or not all(isinstance(p, str) for p in key):
            raise CodecSchemaError(f"metadata key {meta['key']!r} is not a JSON array of strings")
        if not isinstance(shape, list) or not all(
            isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in shape
        ):
            raise CodecSchemaError(f"metadata shape {meta['shape']!r} is not a list of sizes")
        try:
            nkey = fmt.normalize_key(tuple(key))
        except ValueError as err:
            raise CodecSchemaError(str(err)) from None
        if fmt.key_to_topic(nkey) != channel.topic:
            raise CodecSchemaError(
                f"metadata key {key} belongs on topic {fmt.key_to_topic(nkey)!r}"
            )
        if schema.name == TENSOR_SCHEMA_NAME:
            if "layout" in meta:
                raise CodecSchemaError("a layout entry on an infogail.Tensor channel")
            check_schema(TENSOR_SCHEMA_NAME, schema.data)
            return cls(nkey, meta["dtype"], tuple(shape))
        if schema.name == IMAGE_SCHEMA_NAME:
            check_schema(IMAGE_SCHEMA_NAME, schema.data)
            if "layout" not in meta:
                raise CodecSchemaError("image channel without a layout entry")
            return cls(nkey, meta["dtype"], tuple(shape), layout=meta["layout"])
        raise CodecSchemaError(
            f"schema {schema.name!r}, expected {TENSOR_SCHEMA_NAME!r} or {IMAGE_SCHEMA_NAME!r}"
        )

    def decode(self, data: bytes | memoryview) -> tuple[np.ndarray, int | None, int | None]:
        """``(values, episode, step)`` of one message (``None, None`` for an image).

        Raises :class:`CodecPayloadError` for a malformed message or one that disagrees with
        the channel's declarations.
        """
        fast = self._fast(data)
        if fast is not None:
            return fast
        if self.is_image:
            return _parse_image(data, self.shape, self.layout), None, None  # type: ignore[arg-type]
        return parse_tensor(data, self.dtype, self.shape)

    def __repr__(self) -> str:
        kind = f"image {self.layout}" if self.is_image else "tensor"
        return f"ChannelCodec({'/'.join(self.key)}: {kind} {self.dtype} {list(self.shape)})"


def decode_message(channel: Any, schema: Any, data: bytes | memoryview) -> np.ndarray:
    """The step's values in one version-2 message (bit-exact, declared dtype and shape).

    Example:
        >>> from mcap.records import Channel, Schema
        >>> enc = TensorEncoder("float64", (2,))
        >>> msg = enc.message(0, 0, enc.wire_values(np.array([[0.25, 2.0]]))[0])
        >>> ch = Channel(id=1, topic="/infogail/data/action", message_encoding="protobuf",
        ...              schema_id=1, metadata={"key": '["action"]', "dtype": "float64",
        ...                                     "shape": "[2]", "format_version": "2"})
        >>> sc = Schema(id=1, name="infogail.Tensor", encoding="protobuf",
        ...             data=tensor_schema_data())
        >>> decode_message(ch, sc, msg)
        array([0.25, 2.  ])
    """
    return ChannelCodec.from_channel(channel, schema).decode(data)[0]

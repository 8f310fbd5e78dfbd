"""Write demonstration episodes (TensorDicts with a time dimension) to an MCAP file.

The layout is specified in ``docs/demo_format.md``. Each episode is committed by an ``end``
record that is flushed to the operating system together with everything before it, so a writer
that dies loses at most the episode in progress.
"""

from __future__ import annotations

import base64
import json
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from tensordict import TensorDictBase

import infogail_trl
from infogail_trl.data import codecs
from infogail_trl.data import format as fmt

__all__ = ["DemoWriter", "Compression", "infer_image_layout"]

Compression = Literal["auto", "zstd", "lz4", "none"]
ImageLayout = Literal["CHW", "HWC", "HW"]

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_AUTO_LZ4_BYTES = 4096  # "auto" picks lz4 when a step holds this many uint8 bytes (frames)
_RESERVED_METADATA = ("format_version", "project", "project_version", "step_duration_ns")
_METADATA_TYPES: dict[str, tuple[type, ...]] = {
    "env_id": (str,),
    "env_config": (dict,),
    "seed": (int, type(None)),
    "expert": (str, dict),
    "mode_names": (list,),
}


@dataclass
class _Channel:
    key: tuple[str, ...]
    dtype: str
    shape: tuple[int, ...]
    nbytes: int
    channel_id: int
    image_channel_id: int | None = None
    image_layout: str | None = None
    encoder: codecs.TensorEncoder | codecs.ImageEncoder | None = None  # version 2


def infer_image_layout(shape: tuple[int, ...]) -> str | None:
    """Image layout of a per-step uint8 shape, or None when it is not an image.

    Example:
        >>> [infer_image_layout(s) for s in [(3, 110, 200), (64, 64, 3), (64, 64), (7,)]]
        ['CHW', 'HWC', 'HW', None]
    """
    if len(shape) == 2 and min(shape) > 0:
        return "HW"
    if len(shape) == 3 and min(shape) > 0:
        if shape[0] in (1, 3):
            return "CHW"
        if shape[-1] in (1, 3):
            return "HWC"
    return None


def _as_bytes(tensor: torch.Tensor) -> memoryview:
    """The little-endian C-order bytes of a tensor, as a flat uint8 view (no copy if possible)."""
    return memoryview(codecs.tensor_to_numpy(tensor).reshape(-1).view(np.uint8))


class DemoWriter:
    """Write demonstration episodes to an MCAP file, one episode or one step at a time.

    Every TensorDict leaf becomes a channel ``/infogail/data/<key path>`` whose dtype and shape
    are declared by the first episode; every later episode must have the same keys, dtypes and
    shapes. In format version 2 (``docs/demo_format.md``) every channel is protobuf with its
    schema in the file: tensors as ``infogail.Tensor`` (plottable numbers), image keys (uint8
    ``[3, H, W]``, ``[H, W, 3]``, ``[H, W]`` or one-channel variants) as ``foxglove.RawImage``,
    the only copy of the frames. Version 1 (``format_version=1``) writes tensors in the
    ``x-infogail-tensor`` encoding and images a second time as JSON on
    ``/infogail/image/<key path>``. Each finished episode is flushed to the OS (and to disk with
    ``fsync=True``).

    Args:
        path: the ``.mcap`` file to create (written in place; see ``overwrite``).
        metadata: file-level metadata, JSON-serialisable values. Recommended keys: ``env_id``
            (str), ``env_config`` (dict), ``seed`` (int), ``expert`` (str or dict),
            ``mode_names`` (list of str, indexed by mode label). ``format_version``,
            ``project``, ``project_version`` and ``step_duration_ns`` are set by the writer.
        compression: chunk compression: ``"zstd"``, ``"lz4"``, ``"none"``, or ``"auto"``
            (default): ``"lz4"`` when a step holds at least 4 KiB of uint8 data (camera frames,
            where zstd decompression would bound reading speed), else ``"zstd"`` (smallest
            files). ``"auto"`` decides at the first episode (the file's header and metadata
            are written then); the others at once. See ``docs/demo_format.md``, section 6.
        chunk_size: a chunk is closed once it holds more than this many bytes (and always at
            episode boundaries).
        image_keys: keys written as Foxglove images: ``None`` picks every uint8 leaf named
            ``"pixels"`` with an image shape; a sequence of keys (layout inferred) or a mapping
            key -> ``"CHW"``/``"HWC"``/``"HW"``; ``()`` writes none.
        step_duration_ns: log time between two steps (a step's log time is its global step
            index times this), so Foxglove plays the file at ``1e9 / step_duration_ns`` Hz.
        fsync: also ``os.fsync`` the file at each episode end (survives a power cut).
        overwrite: replace an existing file instead of raising ``FileExistsError``.
        format_version: the layout to write: ``2`` (protobuf channels) or ``1`` (the previous
            layout, still read); default ``format.FORMAT_VERSION``.

    Example:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.data import DemoWriter, load_demos
        >>> path = tempfile.mkdtemp() + "/demo.mcap"
        >>> episode = TensorDict(observation=torch.randn(5, 10), action=torch.randn(5, 2),
        ...                      mode=torch.zeros(5, dtype=torch.long), batch_size=[5])
        >>> with DemoWriter(path, metadata={"env_id": "circles", "mode_names": ["a"]}) as w:
        ...     w.write_episode(episode)
        ...     for step in episode.unbind(0):
        ...         w.add_step(step)
        ...     w.end_episode()
        0
        1
        >>> demos = load_demos(path)
        >>> demos.batch_size, demos["episode"].tolist()
        (torch.Size([10]), [0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, Any] | None = None,
        compression: Compression = "auto",
        chunk_size: int = 1 << 20,
        image_keys: Sequence[str | tuple[str, ...]]
        | Mapping[str | tuple[str, ...], ImageLayout]
        | None = None,
        step_duration_ns: int = 100_000_000,
        fsync: bool = False,
        overwrite: bool = False,
        format_version: int = fmt.FORMAT_VERSION,
    ) -> None:
        if format_version not in fmt.READABLE_VERSIONS or isinstance(format_version, bool):
            raise ValueError(
                f"DemoWriter: format_version must be one of {fmt.READABLE_VERSIONS}, "
                f"got {format_version!r}"
            )
        self.format_version = int(format_version)
        if compression != "auto" and compression not in _COMPRESSION:
            raise ValueError(
                "DemoWriter: compression must be 'auto', "
                f"{', '.join(repr(c) for c in _COMPRESSION)}, got {compression!r}"
            )
        if not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"DemoWriter: chunk_size must be a positive int, got {chunk_size!r}")
        if not isinstance(step_duration_ns, int) or step_duration_ns < 1:
            raise ValueError(
                f"DemoWriter: step_duration_ns must be a positive int, got {step_duration_ns!r}"
            )
        self._metadata = self._check_metadata(dict(metadata or {}))
        self._metadata.update(
            format_version=self.format_version,
            project="infogail-trl",
            project_version=infogail_trl.__version__,
            step_duration_ns=step_duration_ns,
        )
        self._mode_names: list[str] | None = self._metadata.get("mode_names")
        self._image_request = self._check_image_keys(image_keys)
        self._chunk_size = chunk_size
        self._step_ns = step_duration_ns
        self._fsync = fsync
        self.path = os.fspath(path)
        self.compression = compression
        self._file = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115
        self._mcap: Writer | None = None
        if compression != "auto":  # else: started by the first episode, once its keys are known
            try:
                self._start(compression)
            except BaseException:
                self._file.close()
                raise
        self._channels: list[_Channel] | None = None
        self._closed = False
        self._tick = 0  # global step counter: log_time = tick * step_duration_ns
        self._next_episode = 0
        self._open: int | None = None  # index of the episode in progress (its start written)
        self._pending: tuple[int, int | None] | None = None  # begin_episode(): (index, mode)
        self._open_mode: int | None = None
        self._mode_from_data = False
        self._open_steps = 0
        self._images: list[tuple[int, int, bytes]] = []
        self._v2_schemas: dict[str, int] = {}  # schema name -> id (format version 2)
        self._image_bytes = 0
        self._committed = 0
        self.steps_written = 0

    def _start(self, compression: str) -> None:
        """Create the MCAP writer: header, metadata record and episode channel, flushed."""
        self.compression = compression
        self._mcap = Writer(
            self._file,
            chunk_size=self._chunk_size,
            compression=_COMPRESSION[compression],
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._mcap.start(
            profile="", library=f"infogail-trl/{infogail_trl.__version__} {LIBRARY_IDENTIFIER}"
        )
        self._mcap.add_metadata(fmt.METADATA_NAME, fmt.encode_metadata(self._metadata))
        schema_id = self._mcap.register_schema(
            fmt.EPISODE_SCHEMA_NAME, "jsonschema", json.dumps(fmt.EPISODE_SCHEMA).encode()
        )
        self._episode_channel = self._mcap.register_channel(
            fmt.EPISODE_TOPIC, "json", schema_id, {"format_version": str(self.format_version)}
        )
        self._sync()

    # ------------------------------------------------------------------ public API
    @property
    def episodes_written(self) -> int:
        """Number of episodes committed so far (discarded ones not counted)."""
        return self._committed

    @property
    def closed(self) -> bool:
        return self._closed

    def write_episode(self, episode: TensorDictBase, *, mode: int | None = None) -> int:
        """Write a whole episode (batch ``[T]`` or ``[1, T]``) and commit it; returns its index.

        ``mode`` is the episode's expert-mode label; by default it is read from a constant
        ``"mode"`` entry, if there is one.
        """
        self._check_usable()
        if self._in_progress is not None:
            raise RuntimeError(
                f"DemoWriter({self.path}): episode {self._in_progress} is in progress; "
                "call end_episode() or discard_episode() before write_episode()"
            )
        td = episode
        if td.batch_dims == 2 and td.batch_size[0] == 1:
            td = td[0]
        if td.batch_dims != 1 or td.batch_size[0] < 1:
            raise ValueError(
                f"DemoWriter.write_episode: expected a TensorDict of batch [T] or [1, T] with "
                f"T >= 1, got batch {list(episode.batch_size)}"
            )
        length = td.batch_size[0]
        leaves = self._leaves(td)
        if mode is None:
            mode = self._mode_of(td, per_step=False)
        self._validate_leaves(leaves, batch_dims=1)
        data = self._wire(leaves)
        self._begin(mode, mode_from_data=False)
        self._write_steps(data, length, leaves)
        return self._end()

    def begin_episode(self, *, mode: int | None = None) -> int:
        """Start an episode explicitly, with its mode label (``add_step`` starts one by itself).

        Returns the episode's index. Its start record is written with its first step.
        """
        self._check_usable()
        if self._in_progress is not None:
            raise RuntimeError(
                f"DemoWriter({self.path}): episode {self._in_progress} is in progress"
            )
        self._mode_name_of(mode)  # checks the label now
        self._pending = (self._next_episode, None if mode is None else int(mode))
        self._next_episode += 1
        return self._pending[0]

    def add_step(self, step: TensorDictBase) -> None:
        """Append one step (batch ``[]`` or ``[1]``) to the episode in progress (or start one)."""
        self._check_usable()
        td = step
        if td.batch_dims == 1 and td.batch_size[0] == 1:
            td = td[0]
        if td.batch_dims != 0:
            raise ValueError(
                f"DemoWriter.add_step: expected a single step (batch [] or [1]), got batch "
                f"{list(step.batch_size)}; use write_episode() for a whole episode"
            )
        leaves = self._leaves(td)
        self._validate_leaves(leaves, batch_dims=0)
        if self._open is None:
            if self._pending is not None:
                index, mode = self._pending
                self._begin(mode, mode_from_data=False, index=index)
            else:
                self._begin(self._mode_of(td, per_step=True), mode_from_data=True)
        elif self._mode_from_data:
            mode = self._mode_of(td, per_step=True)
            if mode != self._open_mode:
                raise ValueError(
                    f"DemoWriter.add_step: 'mode' changed within episode {self._open} "
                    f"(was {self._open_mode}, now {mode}); begin_episode(mode=...) to label an "
                    "episode explicitly"
                )
        leaves = {k: v.unsqueeze(0) for k, v in leaves.items()}
        self._write_steps(self._wire(leaves), 1, leaves)

    def end_episode(self) -> int:
        """Commit the episode in progress (flushed to the OS); returns its index."""
        self._check_usable()
        if self._in_progress is None:
            raise RuntimeError(f"DemoWriter({self.path}): no episode in progress")
        if self._open is None:
            raise ValueError(
                f"DemoWriter({self.path}): episode {self._in_progress} has no steps; "
                "discard_episode() it instead"
            )
        return self._end()

    def discard_episode(self, reason: str = "discarded") -> None:
        """Drop the episode in progress: an ``abort`` record tells readers to skip it."""
        self._check_usable()
        if self._in_progress is None:
            raise RuntimeError(f"DemoWriter({self.path}): no episode in progress")
        if self._open is None:  # begun, but nothing written yet
            self._pending = None
            return
        self._abort(reason)

    @property
    def _in_progress(self) -> int | None:
        """Index of the episode in progress (begun or with steps), if any."""
        if self._open is not None:
            return self._open
        return None if self._pending is None else self._pending[0]

    def close(self) -> None:
        """Finish the file (summary and footer). An episode still in progress is discarded."""
        if self._closed:
            return
        try:
            if self._in_progress is not None:
                warnings.warn(
                    f"DemoWriter({self.path}): episode {self._in_progress} "
                    f"({self._open_steps if self._open is not None else 0} steps) was never "
                    "ended and is discarded",
                    stacklevel=2,
                )
                if self._open is not None:
                    self._abort("writer closed before end_episode()")
                self._pending = None
            if self._mcap is None:
                self._start("zstd")
            self._mcap.finish()
            self._sync(force_fsync=self._fsync)
        finally:
            self._closed = True
            self._file.close()

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and not self._closed:
            self._pending = None
            if self._open is not None:
                try:
                    self._abort(f"{exc_type.__name__}: {exc}")
                except Exception:  # the original exception matters more
                    pass
        self.close()

    def __repr__(self) -> str:
        return (
            f"DemoWriter(path={self.path!r}, compression={self.compression!r}, "
            f"episodes={self.episodes_written}, closed={self._closed})"
        )

    # ------------------------------------------------------------------ validation
    def _check_usable(self) -> None:
        if self._closed:
            raise RuntimeError(f"DemoWriter({self.path}) is closed")

    @staticmethod
    def _check_metadata(metadata: dict[str, Any]) -> dict[str, Any]:
        for key in _RESERVED_METADATA:
            if key in metadata:
                raise ValueError(f"DemoWriter: metadata[{key!r}] is set by the writer itself")
        for key, types in _METADATA_TYPES.items():
            if key in metadata and not isinstance(metadata[key], types):
                names = " or ".join("None" if t is type(None) else t.__name__ for t in types)
                raise ValueError(
                    f"DemoWriter: metadata[{key!r}] must be {names}, got {metadata[key]!r}"
                )
        names = metadata.get("mode_names")
        if names is not None and not all(isinstance(n, str) for n in names):
            raise ValueError(f"DemoWriter: metadata['mode_names'] must be strings, got {names!r}")
        fmt.encode_metadata(metadata)  # JSON-serialisable?
        return metadata

    @staticmethod
    def _check_image_keys(image_keys) -> dict[tuple[str, ...], str | None] | None:
        if image_keys is None:
            return None
        if isinstance(image_keys, str):
            image_keys = [image_keys]
        if isinstance(image_keys, Mapping):
            out = {fmt.normalize_key(k): v for k, v in image_keys.items()}
        else:
            out = {fmt.normalize_key(k): None for k in image_keys}
        for key, layout in out.items():
            if layout is not None and layout not in ("CHW", "HWC", "HW"):
                raise ValueError(
                    f"DemoWriter: image layout of {key} must be 'CHW', 'HWC' or 'HW', "
                    f"got {layout!r}"
                )
        return out

    @staticmethod
    def _leaves(td: TensorDictBase) -> dict[tuple[str, ...], Any]:
        leaves: dict[tuple[str, ...], Any] = {}
        for key, value in td.items(include_nested=True, leaves_only=True):
            nkey = fmt.normalize_key(key)
            if not isinstance(value, torch.Tensor):
                raise ValueError(
                    f"DemoWriter: key {nkey} holds a {type(value).__name__}, not a tensor; "
                    "only tensors can be stored"
                )
            if len(nkey) == 1 and nkey[0] in fmt.RESERVED_KEYS:
                raise ValueError(
                    f"DemoWriter: top-level key {nkey[0]!r} is reserved (the reader adds "
                    f"{fmt.RESERVED_KEYS}); rename it"
                )
            fmt.dtype_name(value.dtype)  # raises for an unsupported dtype, naming it
            leaves[nkey] = value
        if not leaves:
            raise ValueError("DemoWriter: the TensorDict has no tensor entries")
        return leaves

    def _validate_leaves(
        self, leaves: dict[tuple[str, ...], torch.Tensor], *, batch_dims: int
    ) -> None:
        b = batch_dims
        if self._channels is None:
            self._declare(leaves, batch_dims=b)
            return
        declared = {ch.key: ch for ch in self._channels}
        if set(leaves) != set(declared):
            missing = sorted(set(declared) - set(leaves))
            extra = sorted(set(leaves) - set(declared))
            raise ValueError(
                f"DemoWriter({self.path}): keys differ from the file's (declared by episode 0): "
                f"missing {missing}, unexpected {extra}"
            )
        for key, value in leaves.items():
            ch = declared[key]
            dtype, shape = fmt.dtype_name(value.dtype), tuple(value.shape[b:])
            if dtype != ch.dtype or shape != ch.shape:
                raise ValueError(
                    f"DemoWriter({self.path}): key {key}: expected {ch.dtype} {list(ch.shape)} "
                    f"per step (declared by episode 0), got {dtype} {list(shape)}"
                )

    def _mode_of(self, td: TensorDictBase, *, per_step: bool) -> int | None:
        if "mode" not in td.keys():
            return None
        mode = td.get("mode")
        if not isinstance(mode, torch.Tensor) or mode.is_floating_point() or mode.is_complex():
            raise ValueError(f"DemoWriter: 'mode' must be an integer tensor, got {mode!r}")
        values = torch.unique(mode.detach().cpu()).tolist()
        if len(values) != 1:
            where = "step" if per_step else "episode"
            raise ValueError(
                f"DemoWriter: 'mode' is not constant within the {where} (values {values}); "
                "pass mode= (write_episode / begin_episode) to label the episode explicitly"
            )
        return int(values[0])

    # ------------------------------------------------------------------ writing
    def _declare(self, leaves: dict[tuple[str, ...], torch.Tensor], *, batch_dims: int) -> None:
        b = batch_dims
        plan: list[tuple[tuple[str, ...], str, tuple[int, ...], int, str | None]] = []
        request = self._image_request
        if request is not None:
            unknown = sorted(set(request) - set(leaves))
            if unknown:
                raise ValueError(f"DemoWriter: image_keys {unknown} are not in the TensorDict")
        for key in sorted(leaves):
            value = leaves[key]
            dtype, shape = fmt.dtype_name(value.dtype), tuple(int(s) for s in value.shape[b:])
            nbytes = int(np.prod(shape, dtype=np.int64)) * value.element_size()
            layout: str | None = None
            if request is None:
                if key[-1] == "pixels" and value.dtype == torch.uint8:
                    layout = infer_image_layout(shape)
            elif key in request:
                if value.dtype != torch.uint8:
                    raise ValueError(f"DemoWriter: image key {key} must be uint8, got {dtype}")
                layout = request[key] or infer_image_layout(shape)
                expected_dims = 2 if layout == "HW" else 3
                if layout is None or len(shape) != expected_dims:
                    raise ValueError(
                        f"DemoWriter: image key {key} has per-step shape {list(shape)}; expected "
                        "[C, H, W], [H, W, C] (C = 1 or 3) or [H, W]"
                    )
                channels_dim = {"CHW": 0, "HWC": -1}.get(layout)
                if channels_dim is not None and shape[channels_dim] not in (1, 3):
                    raise ValueError(
                        f"DemoWriter: image key {key} ({layout}) needs 1 or 3 channels, "
                        f"got shape {list(shape)}"
                    )
            plan.append((key, dtype, shape, nbytes, layout))
        # everything is checked: register the channels (nothing is written before this point)
        if self._mcap is None:  # "auto": lz4 for image-sized uint8 data, zstd otherwise
            uint8_bytes = sum(nb for _k, dt, _s, nb, _l in plan if dt == "uint8")
            self._start("lz4" if uint8_bytes >= _AUTO_LZ4_BYTES else "zstd")
        if self.format_version >= 2:
            self._channels = [self._register_v2(*entry) for entry in plan]
            return
        image_schema: int | None = None
        channels: list[_Channel] = []
        for key, dtype, shape, nbytes, layout in plan:
            schema_id = self._mcap.register_schema(
                fmt.TENSOR_SCHEMA_NAME, fmt.TENSOR_SCHEMA_ENCODING, fmt.tensor_schema(dtype, shape)
            )
            channel_id = self._mcap.register_channel(
                fmt.key_to_topic(key),
                fmt.TENSOR_ENCODING,
                schema_id,
                {
                    "key": json.dumps(list(key)),
                    "dtype": dtype,
                    "shape": json.dumps(list(shape)),
                    "format_version": str(self.format_version),
                },
            )
            ch = _Channel(key, dtype, shape, nbytes, channel_id)
            if layout is not None:
                if image_schema is None:
                    image_schema = self._mcap.register_schema(
                        fmt.FOXGLOVE_RAW_IMAGE_NAME,
                        "jsonschema",
                        json.dumps(fmt.FOXGLOVE_RAW_IMAGE_SCHEMA).encode(),
                    )
                ch.image_channel_id = self._mcap.register_channel(
                    fmt.key_to_topic(key, fmt.IMAGE_PREFIX),
                    "json",
                    image_schema,
                    {
                        "key": json.dumps(list(key)),
                        "layout": layout,
                        "source_topic": fmt.key_to_topic(key),
                    },
                )
                ch.image_layout = layout
            channels.append(ch)
        self._channels = channels

    def _register_v2(
        self,
        key: tuple[str, ...],
        dtype: str,
        shape: tuple[int, ...],
        nbytes: int,
        layout: str | None,
    ) -> _Channel:
        """Register a version-2 channel (its schema record once per kind) with its encoder."""
        name = codecs.TENSOR_SCHEMA_NAME if layout is None else codecs.IMAGE_SCHEMA_NAME
        schemas = self._v2_schemas
        if name not in schemas:
            data = codecs.tensor_schema_data() if layout is None else codecs.image_schema_data()
            schemas[name] = self._mcap.register_schema(name, codecs.PROTOBUF, data)
        metadata = {
            "key": json.dumps(list(key)),
            "dtype": dtype,
            "shape": json.dumps(list(shape)),
            "format_version": str(self.format_version),
        }
        if layout is None:
            encoder: codecs.TensorEncoder | codecs.ImageEncoder = codecs.TensorEncoder(dtype, shape)
        else:
            metadata["layout"] = layout
            encoder = codecs.ImageEncoder("/".join(key), shape, layout)
        channel_id = self._mcap.register_channel(
            fmt.key_to_topic(key), codecs.PROTOBUF, schemas[name], metadata
        )
        return _Channel(key, dtype, shape, nbytes, channel_id, None, layout, encoder)

    def _wire(self, leaves: dict[tuple[str, ...], torch.Tensor]) -> list[tuple[_Channel, Any]]:
        """Per channel, the flat bytes of steps ``[T, ...]``: raw (v1) or message values (v2)."""
        out = []
        for ch in self._channels:  # type: ignore[union-attr]
            if ch.encoder is None:
                out.append((ch, _as_bytes(leaves[ch.key])))
            else:
                rows = ch.encoder.wire_values(codecs.tensor_to_numpy(leaves[ch.key]))
                out.append((ch, memoryview(rows.reshape(-1))))
        return out

    def _event(self, record: dict[str, Any], tick: int) -> None:
        data = json.dumps(record, sort_keys=True, separators=(",", ":")).encode()
        t = tick * self._step_ns
        self._mcap.add_message(self._episode_channel, t, data, t, sequence=record["episode"])

    def _mode_name_of(self, mode: int | None) -> str | None:
        if mode is None or self._mode_names is None:
            return None
        if not 0 <= int(mode) < len(self._mode_names):
            raise ValueError(
                f"DemoWriter: mode {mode} has no name in metadata['mode_names'] "
                f"({len(self._mode_names)} names)"
            )
        return self._mode_names[int(mode)]

    def _begin(self, mode: int | None, *, mode_from_data: bool, index: int | None = None) -> int:
        mode = None if mode is None else int(mode)
        mode_name = self._mode_name_of(mode)
        if index is None:
            index = self._next_episode
            self._next_episode += 1
        self._event(
            {"event": "start", "episode": index, "mode": mode, "mode_name": mode_name},
            self._tick,
        )
        self._mcap.flush()  # the start record is on disk: a crash now is accounted for
        self._pending = None
        self._open, self._open_mode, self._mode_name = index, mode, mode_name
        self._mode_from_data = mode_from_data
        self._open_steps = 0
        return index

    def _write_steps(self, data, length: int, leaves) -> None:
        episode = self._open
        header = fmt.PAYLOAD_HEADER.pack
        add = self._mcap.add_message
        version2 = self.format_version >= 2
        for t in range(length):
            step = self._open_steps + t
            log_time = (self._tick + t) * self._step_ns
            prefix = b"" if version2 else header(episode, step)
            for ch, raw in data:
                if version2:
                    n = ch.encoder.nbytes  # type: ignore[union-attr]
                    row = raw[t * n : (t + 1) * n]
                    if ch.image_layout is None:
                        message = ch.encoder.message(episode, step, row)  # type: ignore[union-attr]
                    else:
                        message = ch.encoder.message(log_time, row)  # type: ignore[union-attr]
                else:
                    n = ch.nbytes
                    message = prefix + raw[t * n : (t + 1) * n]
                add(ch.channel_id, log_time, message, log_time, step)
        for ch in self._channels:  # type: ignore[union-attr]
            if ch.image_channel_id is not None:
                self._buffer_images(ch, leaves[ch.key], length)
        self._open_steps += length
        self._tick += length
        self.steps_written += length
        if self._image_bytes > self._chunk_size:
            self._flush_images()

    def _buffer_images(self, ch: _Channel, frames: torch.Tensor, length: int) -> None:
        frames = frames.detach().to("cpu")
        if ch.image_layout == "CHW":
            frames = frames.permute(0, 2, 3, 1)
        elif ch.image_layout == "HW":
            frames = frames.unsqueeze(-1)
        hwc = frames.contiguous().numpy()
        _, height, width, channels = hwc.shape
        encoding = "rgb8" if channels == 3 else "mono8"
        frame_id = json.dumps("/".join(ch.key))
        head = f'"frame_id":{frame_id},"width":{width},"height":{height},'
        head += f'"encoding":"{encoding}","step":{width * channels},"data":"'
        for t in range(length):
            log_time = (self._tick + t) * self._step_ns
            sec, nsec = divmod(log_time, 1_000_000_000)
            data = (
                f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},{head}'.encode()
                + base64.b64encode(hwc[t])
                + b'"}'
            )
            self._images.append((ch.image_channel_id, log_time, data))  # type: ignore[arg-type]
            self._image_bytes += len(data)

    def _flush_images(self) -> None:
        if not self._images:
            return
        self._mcap.flush()  # close the tensor chunk: image chunks hold images only
        for channel_id, log_time, data in self._images:
            self._mcap.add_message(channel_id, log_time, data, log_time)
        self._mcap.flush()
        self._images.clear()
        self._image_bytes = 0

    def _end(self) -> int:
        episode = self._open
        self._mcap.flush()
        self._flush_images()
        self._event(
            {
                "event": "end",
                "episode": episode,
                "length": self._open_steps,
                "mode": self._open_mode,
                "mode_name": self._mode_name,
            },
            self._tick - 1,
        )
        self._sync(force_fsync=self._fsync)
        self._open = None
        self._committed += 1
        return episode  # type: ignore[return-value]

    def _abort(self, reason: str) -> None:
        episode = self._open
        self._images.clear()
        self._image_bytes = 0
        self._event(
            {"event": "abort", "episode": episode, "length": self._open_steps, "reason": reason},
            self._tick - 1 if self._open_steps else self._tick,
        )
        self._sync(force_fsync=self._fsync)
        self._open = None

    def _sync(self, *, force_fsync: bool = False) -> None:
        self._mcap.flush()
        self._file.flush()
        if force_fsync:
            os.fsync(self._file.fileno())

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
"""

from __future__ import annotations

import glob
import json
import os
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict

from infogail_trl.data import codecs
from infogail_trl.data import format as fmt
from infogail_trl.data._scan import (
    MAGIC,
    OP_CHUNK,
    Channel,
    Message,
    Metadata,
    RecordScanner,
    Schema,
)
from infogail_trl.data.errors import (
    DemoCorruptError,
    DemoIntegrityWarning,
    DemoSchemaError,
    DemoTruncatedError,
    DemoVersionError,
    NotADemoFileError,
)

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

OnTruncated = Literal["warn", "raise", "ignore"]
_PROJECT = "infogail-trl"  # the writer's metadata "project": such files have every CRC
PathsLike = str | os.PathLike[str] | Iterable[str | os.PathLike[str]]
KeyLike = str | tuple[str, ...]


class DemoTruncatedWarning(UserWarning):
    """A truncated file was read: its complete episodes were kept, the rest was lost."""


@dataclass(frozen=True)
class KeySpec:
    """What a file declares about one stored key: dtype name and per-step shape."""

    key: tuple[str, ...]
    dtype: str
    shape: tuple[int, ...]
    nbytes: int = field(init=False, repr=False, compare=False)  # bytes of one step

    def __post_init__(self) -> None:
        size = int(np.prod(self.shape, dtype=np.int64)) * self.np_dtype.itemsize
        object.__setattr__(self, "nbytes", size)

    @property
    def np_dtype(self) -> np.dtype:
        return fmt.DTYPES[self.dtype][1]

    @property
    def torch_dtype(self) -> torch.dtype:
        return fmt.DTYPES[self.dtype][0]


@dataclass
class _Open:
    """The episode being read."""

    index: int
    mode: int | None
    mode_name: str | None
    keep: bool
    tick: int  # global step of the episode's step 0
    counts: dict[int, int] = field(default_factory=dict)
    payloads: dict[int, list[memoryview | np.ndarray]] = field(default_factory=dict)


@dataclass
class _Episode:
    index: int
    mode: int | None
    mode_name: str | None
    length: int
    payloads: dict[int, list[memoryview | np.ndarray]]  # v1: raw bytes; v2: decoded arrays


def _check_on_truncated(on_truncated: str) -> None:
    if on_truncated not in ("warn", "raise", "ignore"):
        raise ValueError(f"on_truncated must be 'warn', 'raise' or 'ignore', got {on_truncated!r}")


def _key_matches(key: tuple[str, ...], requested: tuple[str, ...]) -> bool:
    return key[: len(requested)] == requested


class _FileReader:
    """The episode state machine over one file's records (see ``docs/demo_format.md``).

    ``scope`` is what is read: ``"data"`` (episode records and tensor chunks), ``"count"``
    (episode records only: tensor chunks are skipped, so steps are not verified) or ``"all"``
    (every chunk, Foxglove images included).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        scope: Literal["data", "count", "all"] = "data",
        keys: Sequence[tuple[str, ...]] | None = None,
        on_truncated: OnTruncated = "warn",
        validate_crcs: bool = True,
    ) -> None:
        _check_on_truncated(on_truncated)
        self.path = os.fspath(path)
        self._scope = scope
        self._requested = list(keys) if keys is not None else None
        self._on_truncated = on_truncated
        self._file = open(self.path, "rb")  # noqa: SIM115
        self._records: Iterator[Any] | None = None
        try:
            self._scanner = RecordScanner(
                self.path,
                self._file,
                wanted=None if scope == "all" else self._wanted,
                known_channels=self._is_known,
                validate_crcs=validate_crcs,
                data_crc=scope != "count",
            )
            if on_truncated == "raise" and not self._scanner.state.tail_complete:
                size = self._scanner.state.size
                if size >= 8:
                    self._file.seek(0)
                    if self._file.read(8) == MAGIC:
                        raise DemoTruncatedError(
                            self.path,
                            "the file has no MCAP footer: it is truncated (its writer did not "
                            "finish); pass on_truncated='warn' to read its complete episodes",
                        )
            self._records = self._scanner.records()
            self._schemas: dict[int, Schema] = {}
            self._channels: dict[int, Channel] = {}
            self._tensor: dict[int, KeySpec] = {}
            self._codecs: dict[int, codecs.ChannelCodec] = {}  # v2 data channels
            # CHW image channels of v2 files: kept in the file's HWC order (a copy without
            # transposing), returned as a [N, C, H, W] view of it (channels_last strides)
            self.hwc: set[int] = set()
            self._by_key: dict[tuple[str, ...], int] = {}
            self._images: dict[tuple[str, ...], str] = {}
            self._collect: set[int] = set()
            self._episode_channel: int | None = None
            self.metadata = self._read_metadata()
            # Files this project wrote have every CRC and exact log times: hold them to that.
            self.strict = self.metadata.get("project") == _PROJECT
            self._scanner.require_crcs = self.strict
            step_ns = self.metadata.get("step_duration_ns")
            self._step_ns = step_ns if isinstance(step_ns, int) and step_ns > 0 else None
            self.version: int = self.metadata["format_version"]
            # Log times are the per-step index: checked in v2 files and in files we wrote.
            self._timed = self._step_ns is not None and (self.strict or self.version >= 2)
        except BaseException:
            self.close()
            raise
        self.complete_episodes = 0
        self.complete_steps = 0
        self.aborted = 0
        self.lost = 0
        self.max_index = -1
        self.modes: Counter = Counter()
        self.lengths: list[int] = []
        self.truncation: str | None = None
        self._keys_checked = False
        self._sealed = False
        self._gather = scope == "data"  # keep payloads (only "data" returns tensors)
        self._select: Callable[[int, int | None, str | None], bool] | None = None
        self._current: _Open | None = None
        self._last = -1
        self._tick = 0  # global steps before the next episode (section 5 of the format)

    # ------------------------------------------------------------------ helpers
    def close(self) -> None:
        if self._records is not None:
            self._records.close()  # type: ignore[attr-defined]
        if hasattr(self, "_scanner"):
            self._scanner.close()
        self._file.close()

    def _corrupt(self, problem: str) -> DemoCorruptError:
        return DemoCorruptError(self.path, problem)

    def _is_known(self, channel_id: int) -> bool:
        return channel_id in self._channels

    def _wanted(self, ids: set[int]) -> bool:
        if self._episode_channel in ids:
            return True
        if self._scope == "count":
            return False
        return any(cid in self._tensor for cid in ids)

    @property
    def scan_state(self):
        return self._scanner.state

    @property
    def keyspecs(self) -> dict[tuple[str, ...], KeySpec]:
        """Every stored key (sorted), with its declared dtype and per-step shape."""
        return {k: self._tensor[self._by_key[k]] for k in sorted(self._by_key)}

    @property
    def image_keys(self) -> dict[tuple[str, ...], str]:
        """Keys also written as Foxglove images, with their topics."""
        return dict(self._images)

    @property
    def collected(self) -> list[int]:
        """Channel ids of the selected keys, in key order."""
        return sorted(self._collect, key=lambda cid: self._tensor[cid].key)

    # ------------------------------------------------------------------ metadata
    def _read_metadata(self) -> dict[str, Any]:
        for record in self._records:
            if isinstance(record, Metadata):
                if record.name == fmt.METADATA_NAME:
                    return self._decode_metadata(record.entries)
                continue
            raise NotADemoFileError(
                self.path,
                f"no {fmt.METADATA_NAME!r} metadata record before the data: an MCAP file, but "
                "not an infogail-trl demonstration file",
            )
        reason = self._scanner.state.stop_reason or "no data"
        raise DemoTruncatedError(
            self.path, f"the file ends before its {fmt.METADATA_NAME!r} metadata record ({reason})"
        )

    def _decode_metadata(self, entries: dict[str, str]) -> dict[str, Any]:
        raw = entries.get("format_version")
        if raw is None:
            raise DemoVersionError(self.path, "the metadata has no format_version")
        try:
            version = json.loads(raw)
        except json.JSONDecodeError:
            version = raw
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise DemoVersionError(self.path, f"malformed format_version {raw!r}")
        if version not in fmt.READABLE_VERSIONS:
            raise DemoVersionError(
                self.path,
                f"format_version {version} is newer than this reader's (it reads "
                f"{', '.join(map(str, fmt.READABLE_VERSIONS))}): upgrade infogail-trl to read it",
            )
        try:
            return fmt.decode_metadata(entries)
        except ValueError as err:
            raise self._corrupt(f"bad metadata record: {err}") from None

    # ------------------------------------------------------------------ channels
    def _on_schema(self, schema: Schema) -> None:
        old = self._schemas.get(schema.id)
        if old is not None and old != schema:
            raise self._corrupt(f"schema id {schema.id} is declared twice, differently")
        self._schemas[schema.id] = schema

    def _on_channel(self, ch: Channel) -> None:
        old = self._channels.get(ch.id)
        if old is not None:
            if old != ch:
                raise self._corrupt(f"channel id {ch.id} is declared twice, differently")
            return
        data_channel = ch.message_encoding == fmt.TENSOR_ENCODING or (
            ch.topic.startswith(fmt.TENSOR_PREFIX) and codecs.is_v2_channel(ch)
        )
        if data_channel:
            if ch.message_encoding == fmt.TENSOR_ENCODING:
                spec = self._tensor_spec(ch)
                self._check_topic(ch, spec.key, fmt.TENSOR_PREFIX)
            else:
                spec = self._v2_spec(ch)
            if spec.key in self._by_key:
                raise DemoSchemaError(self.path, f"key {spec.key} has two channels")
            if self._sealed:
                raise DemoSchemaError(
                    self.path,
                    f"the channel of key {spec.key} is declared after the first episode ended: "
                    "every episode of a file must store the same keys",
                )
            self._tensor[ch.id] = spec
            self._by_key[spec.key] = ch.id
            if self._requested is None or any(_key_matches(spec.key, r) for r in self._requested):
                self._collect.add(ch.id)
        elif ch.topic == fmt.EPISODE_TOPIC:
            if ch.message_encoding != "json" or self._episode_channel is not None:
                raise self._corrupt(f"bad or repeated {fmt.EPISODE_TOPIC} channel")
            self._episode_channel = ch.id
        elif ch.topic.startswith(fmt.IMAGE_PREFIX) and "key" in ch.metadata:
            try:
                key = fmt.normalize_key(json.loads(ch.metadata["key"]))
            except (ValueError, TypeError):
                raise self._corrupt(f"channel {ch.topic}: malformed 'key' metadata") from None
            self._check_topic(ch, key, fmt.IMAGE_PREFIX)
            self._images[key] = ch.topic
        self._channels[ch.id] = ch

    def _check_topic(self, ch: Channel, key: tuple[str, ...], prefix: str) -> None:
        """A channel's ``key`` metadata and its topic name the same key."""
        expected = fmt.key_to_topic(key, prefix)
        if ch.topic != expected:
            raise DemoSchemaError(
                self.path,
                f"channel {ch.id}: its metadata key {list(key)} belongs on topic {expected!r}, "
                f"but its topic is {ch.topic!r} (the channel record was altered)",
            )

    def _v2_spec(self, ch: Channel) -> KeySpec:
        """The declarations of a version-2 data channel (its codec is kept for decoding)."""
        if self.version != 2:
            raise DemoVersionError(
                self.path,
                f"channel {ch.id} ({ch.topic}) is a format_version 2 channel in a "
                f"format_version {self.version} file",
            )
        try:
            codec = codecs.ChannelCodec.from_channel(ch, self._schemas.get(ch.schema_id))
        except (codecs.CodecSchemaError, ValueError) as err:
            raise DemoSchemaError(self.path, str(err)) from None
        self._codecs[ch.id] = codec
        spec = KeySpec(codec.key, codec.dtype, codec.shape)
        if codec.is_image:  # the data channel itself is the image (foxglove.RawImage)
            self._images[codec.key] = ch.topic
            if codec.layout == "CHW":
                self.hwc.add(ch.id)
        return spec

    def _tensor_spec(self, ch: Channel) -> KeySpec:
        where = f"channel {ch.id} ({ch.topic})"
        meta = ch.metadata
        try:
            key = fmt.normalize_key(json.loads(meta["key"]))
            dtype = meta["dtype"]
            shape = json.loads(meta["shape"])
        except KeyError as err:
            raise DemoSchemaError(self.path, f"{where}: no {err.args[0]!r} metadata") from None
        except (ValueError, TypeError) as err:
            raise DemoSchemaError(self.path, f"{where}: malformed metadata ({err})") from None
        if dtype not in fmt.DTYPES:
            raise DemoSchemaError(
                self.path, f"{where}: unknown dtype {dtype!r} (known: {', '.join(fmt.DTYPES)})"
            )
        if not (
            isinstance(shape, list)
            and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
            and len(shape) <= 32
            and int(np.prod(shape, dtype=np.float64)) < 2**40
        ):
            raise DemoSchemaError(self.path, f"{where}: malformed shape {meta['shape']!r}")
        version = meta.get("format_version", "1")
        if version != "1" or self.version != 1:
            raise DemoVersionError(
                self.path,
                f"{where}: a format_version {version} x-infogail-tensor channel in a "
                f"format_version {self.version} file",
            )
        schema = self._schemas.get(ch.schema_id)
        if schema is None:
            raise self._corrupt(f"{where}: its schema (id {ch.schema_id}) was never declared")
        if schema.name != fmt.TENSOR_SCHEMA_NAME or schema.encoding != fmt.TENSOR_SCHEMA_ENCODING:
            raise DemoSchemaError(
                self.path, f"{where}: schema {schema.name!r} ({schema.encoding!r}) is not a tensor"
            )
        try:
            declared = json.loads(schema.data)
            if not isinstance(declared, dict):
                raise TypeError("not a JSON object")
            sdtype, sshape = declared["dtype"], declared["shape"]
        except (ValueError, KeyError, TypeError) as err:
            raise DemoSchemaError(self.path, f"{where}: malformed schema ({err})") from None
        if sdtype != dtype or sshape != shape or declared.get("byte_order") != "little":
            raise DemoSchemaError(
                self.path,
                f"{where}: its metadata declares {dtype} {shape} but its schema declares "
                f"{sdtype} {sshape} ({declared.get('byte_order')}-endian)",
            )
        return KeySpec(key, dtype, tuple(shape))

    def check_requested_keys(self) -> None:
        """Every requested key names a stored key (or a sub-tree of them)."""
        if self._keys_checked or self._requested is None:
            return
        self._keys_checked = True
        for r in self._requested:
            if not any(_key_matches(k, r) for k in self._by_key):
                stored = ", ".join("/".join(k) for k in sorted(self._by_key)) or "none"
                raise DemoSchemaError(self.path, f"key {r} is not stored (stored keys: {stored})")

    # ------------------------------------------------------------------ episodes
    def episodes(
        self, select: Callable[[int, int | None, str | None], bool] | None = None
    ) -> Iterator[_Episode]:
        """Yield the complete, selected episodes; afterwards the counters describe the file."""
        verify = self._scope != "count"
        self._select = select
        tensor = self._tensor
        try:
            for record in self._records:
                if isinstance(record, Message):
                    spec = tensor.get(record.channel_id)
                    if spec is not None:
                        if verify:  # "count" skips tensor chunks (when indexed): ignore them
                            self._on_tensor(record.channel_id, spec, record)
                    elif record.channel_id == self._episode_channel:
                        done = self._on_event(record)
                        if done is not None:
                            yield done
                    elif record.channel_id not in self._channels:
                        raise self._corrupt(
                            f"a message on undeclared channel id {record.channel_id}"
                        )
                elif isinstance(record, Channel):
                    self._on_channel(record)
                elif isinstance(record, Schema):
                    self._on_schema(record)
        finally:
            self.close()
        current = self._current
        state = self._scanner.state
        if state.truncated:
            self.truncation = state.stop_reason
            cut_chunk = state.partial_opcode == OP_CHUNK  # a cut chunk: an episode was going on
            self.lost = 1 if current is not None or cut_chunk else 0
            if self._on_truncated == "raise":
                raise DemoTruncatedError(self.path, self.truncation_message(current))
            if self._on_truncated == "warn":
                warnings.warn(self.truncation_message(current), DemoTruncatedWarning, stacklevel=2)
        elif current is not None:
            raise self._corrupt(f"episode {current.index} has no end record in a finished file")
        if self._episode_channel is None and state.chunks:
            raise DemoSchemaError(self.path, f"no {fmt.EPISODE_TOPIC} channel")
        if self._by_key:
            self.check_requested_keys()

    def _on_tensor(self, cid: int, spec: KeySpec, record: Message) -> None:
        current = self._current
        if current is None:
            raise self._corrupt(f"a message of key {spec.key} outside any episode")
        data = record.data
        codec = self._codecs.get(cid)
        if codec is None:  # version 1: (episode, step) header, then the raw tensor
            if len(data) < 16:
                raise self._corrupt(f"key {spec.key}: a {len(data)}-byte message")
            episode, step = fmt.PAYLOAD_HEADER.unpack_from(data, 0)
            if len(data) != 16 + spec.nbytes:
                raise DemoSchemaError(
                    self.path,
                    f"key {spec.key}, episode {episode} step {step}: {len(data) - 16} bytes of "
                    f"data, but the declared {spec.dtype} {list(spec.shape)} takes {spec.nbytes}",
                )
            value: memoryview | np.ndarray = data[16:]
        else:
            try:
                value, episode, step = codec.decode(data)
            except (codecs.CodecPayloadError, ValueError) as err:
                raise self._corrupt(
                    f"key {spec.key}, episode {current.index}, message {record.sequence}: {err}"
                ) from None
            if episode is None:  # an image: its place is the message's sequence and log time
                episode, step = current.index, record.sequence
                if cid in self.hwc:
                    value = value.transpose(1, 2, 0)  # back to the rows' own (HWC) order
            elif step != record.sequence:
                raise self._corrupt(
                    f"key {spec.key}, episode {episode}: step {step} in a message whose "
                    f"sequence is {record.sequence}"
                )
        if episode != current.index:
            raise self._corrupt(
                f"key {spec.key}: a message of episode {episode} inside episode {current.index}"
            )
        seen = current.counts.get(cid, 0)
        if step != seen:
            raise self._corrupt(
                f"key {spec.key}, episode {episode}: step {step} where step {seen} was expected "
                "(a step is missing or out of place)"
            )
        if self._timed and record.log_time != (current.tick + step) * self._step_ns:
            raise self._corrupt(
                f"key {spec.key}, episode {episode} step {step}: log time {record.log_time}, "
                f"expected {(current.tick + step) * self._step_ns} (a step is misplaced)"
            )
        current.counts[cid] = seen + 1
        if current.keep and self._gather and cid in self._collect:
            current.payloads.setdefault(cid, []).append(value)

    def _on_event(self, record: Message) -> _Episode | None:
        """Handle a start/end/abort record; returns the episode an end record completes."""
        event = self._event(record)
        kind, index = event["event"], event["episode"]
        current = self._current
        if kind == "start":
            if current is not None:
                raise self._corrupt(f"episode {index} starts before episode {current.index} ended")
            if index <= self._last:
                raise self._corrupt(
                    f"episode {index} comes after episode {self._last} (a repeated or misplaced "
                    "episode)"
                )
            self._check_time(record, index, "start", self._tick)
            if index > self._last + 1 and not self.strict:
                missing = f"{self._last + 1}" + (f"..{index - 1}" if index > self._last + 2 else "")
                warnings.warn(
                    f"{self.path}: episode {index} follows episode {self._last}: episode(s) "
                    f"{missing} are not in the file (discarded by the writer, or lost)",
                    DemoIntegrityWarning,
                    stacklevel=4,
                )
            mode, name = event.get("mode"), event.get("mode_name")
            select = self._select
            keep = select is None or select(index, mode, name)
            self._current = _Open(index, mode, name, keep, self._tick)
            self._last = self.max_index = index
            return None
        if current is None or current.index != index:
            raise self._corrupt(f"an {kind} record for episode {index}, which is not open")
        if kind == "abort":
            written = event.get("length", 0)
            if not isinstance(written, int) or isinstance(written, bool) or written < 0:
                raise self._corrupt(f"episode {index}: abort record length {written!r}")
            self._check_time(record, index, "abort", self._tick + max(written - 1, 0))
            self._tick += written
            self._current = None
            self.aborted += 1
            return None
        if kind != "end":
            raise self._corrupt(f"unknown episode event {kind!r}")
        length = event.get("length")
        if not isinstance(length, int) or isinstance(length, bool) or length < 1:
            raise self._corrupt(f"episode {index}: end record length {length!r}")
        self._check_time(record, index, "end", self._tick + length - 1)
        self._tick += length
        if self._scope != "count":
            self._verify_lengths(current, length)
        self._sealed = True
        self.check_requested_keys()
        self.complete_episodes += 1
        self.complete_steps += length
        self.lengths.append(length)
        self.modes[(current.mode, current.mode_name)] += 1
        self._current = None
        if not current.keep:
            return None
        return _Episode(index, current.mode, current.mode_name, length, current.payloads)

    def _check_time(self, record: Message, index: int, kind: str, step: int) -> None:
        """An episode record's log time is its global step times ``step_duration_ns`` (checked
        in v2 files and files this project wrote): a different one means steps or episodes
        before it are missing or repeated."""
        if not self._timed or record.log_time == step * self._step_ns:
            return
        found = record.log_time / self._step_ns
        raise self._corrupt(
            f"the {kind} record of episode {index} is at global step {found:g}, where step "
            f"{step} was expected: episodes or steps before it are missing or repeated "
            f"(episodes read so far: {self.complete_episodes} complete, {self.aborted} aborted)"
        )

    def truncation_message(self, current: _Open | None) -> str:
        if current is not None:
            steps = min((current.counts.get(c, 0) for c in self._tensor), default=0)
            on_disk = f", {steps} of its steps on disk" if self._scope != "count" else ""
            lost = f"; lost 1 incomplete episode (episode {current.index}{on_disk})"
        elif self.lost:
            lost = f"; lost 1 incomplete episode (episode {self.max_index + 1}: its start was cut)"
        else:
            lost = "; no episode in progress was lost"
        return (
            f"{self.path}: truncated file ({self.truncation}; its writer probably died): "
            f"read {self.complete_episodes} complete episode(s), {self.complete_steps} steps{lost}"
        )

    def _event(self, record: Message) -> dict[str, Any]:
        try:
            event = json.loads(bytes(record.data))
        except (ValueError, UnicodeDecodeError):
            raise self._corrupt("an episode record that is not JSON") from None
        if not (
            isinstance(event, dict)
            and isinstance(event.get("event"), str)
            and isinstance(event.get("episode"), int)
            and not isinstance(event.get("episode"), bool)
            and event["episode"] >= 0
        ):
            raise self._corrupt(f"malformed episode record {event!r}")
        mode, name = event.get("mode"), event.get("mode_name")
        if (mode is not None and (not isinstance(mode, int) or isinstance(mode, bool))) or (
            name is not None and not isinstance(name, str)
        ):
            raise self._corrupt(f"malformed mode in episode record {event!r}")
        return event

    def _verify_lengths(self, current: _Open, length: int) -> None:
        if not self._tensor:
            raise DemoSchemaError(self.path, f"episode {current.index} ended, but no key is stored")
        for cid, spec in self._tensor.items():
            n = current.counts.get(cid, 0)
            if n != length:
                raise self._corrupt(
                    f"episode {current.index}: key {spec.key} has {n} steps, its end record "
                    f"says {length} (a missing channel or missing steps)"
                )


# ---------------------------------------------------------------------- arrays
def _hwc(shape: tuple[int, ...]) -> tuple[int, ...]:
    """The HWC shape of a CHW per-step shape."""
    channels, height, width = shape
    return height, width, channels


def _fill(
    spec: KeySpec,
    flat: np.ndarray,
    row: int,
    payloads: list,
    *,
    src_hwc: bool = False,
    dst_hwc: bool = False,
) -> None:
    """Copy an episode's step values into ``flat`` from step ``row`` on: v1 payloads are raw
    bytes, v2 ones decoded arrays; ``src_hwc``/``dst_hwc``: a CHW key's values are (to be)
    stored in HWC order, so that files of both layouts load together."""
    size = spec.nbytes
    if not size or not payloads:
        return
    if src_hwc == dst_hwc and not isinstance(payloads[0], np.ndarray):
        pos = row * size
        with memoryview(flat) as view:
            for payload in payloads:
                view[pos : pos + size] = payload
                pos += size
        return
    typed = flat.view(spec.np_dtype).reshape(
        flat.size // size, *(_hwc(spec.shape) if dst_hwc else spec.shape)
    )
    for i, value in enumerate(payloads, row):
        if not isinstance(value, np.ndarray):  # v1 bytes, in the declared order
            value = np.frombuffer(value, dtype=spec.np_dtype).reshape(spec.shape)
        if src_hwc != dst_hwc:
            value = value.transpose(2, 0, 1) if src_hwc else value.transpose(1, 2, 0)
        typed[i] = value


def _to_tensor(
    path: str, spec: KeySpec, buf: bytearray | np.ndarray, n: int, *, hwc: bool = False
) -> torch.Tensor:
    array = np.frombuffer(buf, dtype=spec.np_dtype)
    if not array.dtype.isnative:
        array = array.astype(array.dtype.newbyteorder("="))
    if spec.dtype == "bool" and array.size and array.view(np.uint8).max() > 1:
        raise DemoCorruptError(path, f"key {spec.key}: a bool byte that is neither 0 nor 1")
    if hwc:  # [N, C, H, W] with channels_last strides
        tensor = torch.from_numpy(array).reshape(n, *_hwc(spec.shape)).permute(0, 3, 1, 2)
    else:
        tensor = torch.from_numpy(array).reshape(n, *spec.shape)
    if tensor.dtype != spec.torch_dtype:
        tensor = tensor.view(spec.torch_dtype)
    return tensor


def _assemble(
    path: str,
    specs: list[KeySpec],
    buffers: list[bytearray] | list[np.ndarray],
    n: int,
    episode_ids: torch.Tensor,
    steps: torch.Tensor,
    hwc: list[bool] | None = None,
) -> TensorDict:
    td = TensorDict({}, batch_size=[n])
    for i, (spec, buf) in enumerate(zip(specs, buffers, strict=True)):
        td.set(spec.key, _to_tensor(path, spec, buf, n, hwc=bool(hwc and hwc[i])))
    td.set("episode", episode_ids)
    td.set("step", steps)
    return td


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
) -> Iterator[tuple[_FileReader, _Episode, int]]:
    """(file reader, raw episode, global episode id) for every selected episode."""
    _check_on_truncated(on_truncated)
    requested = _normalize_keys(keys)
    wanted_episodes = _episode_filter(episodes)
    offset = 0
    for path in resolve_demo_paths(paths_or_glob):
        reader = _FileReader(path, scope=scope, keys=requested, on_truncated=on_truncated)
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
        specs = [reader._tensor[c] for c in channels]
        n = raw.length
        buffers = [np.empty(n * spec.nbytes, dtype=np.uint8) for spec in specs]
        hwc = [c in reader.hwc for c in channels]
        for spec, buf, c, h in zip(specs, buffers, channels, hwc, strict=True):
            _fill(spec, buf, 0, raw.payloads.get(c, []), src_hwc=h, dst_hwc=h)
        raw.payloads.clear()
        yield _assemble(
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
    _check_on_truncated(on_truncated)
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
        file_specs = [reader._tensor[c] for c in channels]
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
            _fill(spec, buf, filled, raw.payloads.get(c, []), src_hwc=c in reader.hwc, dst_hwc=h)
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
    return _assemble(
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
        reader = _FileReader(path, scope="count", keys=requested, on_truncated="ignore")
        for _ in reader.episodes(lambda *a: False):
            pass
        if reader.keyspecs:
            return [reader._tensor[c] for c in reader.collected]
    return []


def _spec_difference(a: list[KeySpec], b: list[KeySpec], first: str) -> str:
    da = {s.key: (s.dtype, list(s.shape)) for s in a}
    db = {s.key: (s.dtype, list(s.shape)) for s in b}
    parts = []
    for key in sorted(set(da) | set(db)):
        if da.get(key) != db.get(key):
            parts.append(f"{'/'.join(key)}: {da.get(key)} in {first}, {db.get(key)} here")
    return "stores different keys than the files before it: " + "; ".join(parts)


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
    reader = _FileReader(path, scope="count", on_truncated="ignore")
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
    reader = _FileReader(path, scope="all" if verify else "count", on_truncated=on_truncated)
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

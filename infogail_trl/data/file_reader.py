"""The reader of one demonstration file: its records, checked, as episodes of raw step values.

:class:`FileReader` is the episode state machine over one file's MCAP records (what
``docs/demo_format.md`` specifies): it checks the metadata, the channel declarations (key
against topic), each step's place (payload header or sequence, and log time) and the episode
sequence, and yields each complete, selected episode as a :class:`RawEpisode` (v1: raw bytes per
step, v2: decoded arrays). :func:`fill_buffer` and :func:`assemble_tensordict` turn those values
into the tensors of a TensorDict. The loading API over files and globs
(:mod:`infogail_trl.data.reader`) and the file summaries (:mod:`infogail_trl.data.info`) are
built on them.

Example:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from infogail_trl.data import DemoWriter
    >>> from infogail_trl.data.file_reader import FileReader
    >>> path = tempfile.mkdtemp() + "/demo.mcap"
    >>> with DemoWriter(path) as w:
    ...     _ = w.write_episode(TensorDict(action=torch.zeros(3, 2), batch_size=[3]))
    >>> reader = FileReader(path)
    >>> [(ep.index, ep.length) for ep in reader.episodes()], reader.collected_specs[0].shape
    ([(0, 3)], (2,))
"""

from __future__ import annotations

import json
import os
import warnings
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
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
    DemoTruncatedWarning,
    DemoVersionError,
    NotADemoFileError,
)

__all__ = [
    "FileReader",
    "KeySpec",
    "OnTruncated",
    "RawEpisode",
    "assemble_tensordict",
    "check_on_truncated",
    "fill_buffer",
]

OnTruncated = Literal["warn", "raise", "ignore"]
_PROJECT = "infogail-trl"  # the writer's metadata "project": such files have every CRC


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
class RawEpisode:
    index: int
    mode: int | None
    mode_name: str | None
    length: int
    payloads: dict[int, list[memoryview | np.ndarray]]  # v1: raw bytes; v2: decoded arrays


def check_on_truncated(on_truncated: str) -> None:
    if on_truncated not in ("warn", "raise", "ignore"):
        raise ValueError(f"on_truncated must be 'warn', 'raise' or 'ignore', got {on_truncated!r}")


def _key_matches(key: tuple[str, ...], requested: tuple[str, ...]) -> bool:
    return key[: len(requested)] == requested


class FileReader:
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
        check_on_truncated(on_truncated)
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

    @property
    def collected_specs(self) -> list[KeySpec]:
        """The declarations of the selected keys, in key order (those of :attr:`collected`)."""
        return [self._tensor[c] for c in self.collected]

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
    ) -> Iterator[RawEpisode]:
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

    def _on_event(self, record: Message) -> RawEpisode | None:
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
        return RawEpisode(index, current.mode, current.mode_name, length, current.payloads)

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


def fill_buffer(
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


def assemble_tensordict(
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

"""A bounds-checked, streaming reader of MCAP records (the part of MCAP this format uses).

It reads the data section front to back without the summary, so it also reads files whose
writer died. Every length is checked against the bytes that exist before anything is allocated,
so a damaged file ends in a :class:`~infogail_trl.data.errors.DemoFormatError`, never in a hang,
a huge allocation or a foreign exception. Chunks whose message indexes show that none of their
channels is wanted are skipped without being read.
"""

from __future__ import annotations

import io
import os
import struct
import threading
import warnings
import zlib
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import lz4.frame
import zstandard
from mcap import records
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError

from infogail_trl.data.errors import (
    DemoCorruptError,
    DemoIntegrityWarning,
    DemoTruncatedError,
    NotADemoFileError,
)

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_DATA_END = 0x0F

_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_CHUNK_FIXED = struct.Struct("<QQQII")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_FOOTER_LEN = 9 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_FOOTER = struct.Struct("<BQQQI")
_DATA_END_LEN = 9 + 4  # opcode, length, data_section_crc
_CRC_BLOCK = 1 << 22  # bytes read at a time for the data-section CRC
_SUMMARY_RECORDS = {
    OP_SCHEMA: records.Schema,
    OP_CHANNEL: records.Channel,
    OP_CHUNK_INDEX: records.ChunkIndex,
    OP_STATISTICS: records.Statistics,
}
_MAX_CHUNK = 1 << 33  # 8 GiB: larger uncompressed sizes are treated as damage
_PREFETCH_MIN = 1 << 18  # chunks this large (uncompressed) are decoded by worker threads
_PREFETCH_DEPTH = 4  # chunks decoded ahead of the one being parsed
# Worker threads pay off only with cores to spare: on a 2-core machine that is also busy they
# made reading slower (measured with bench/demos.py), so they are used from 4 CPUs on.


def _default_workers() -> int:
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return 2 if cpus >= 4 else 0


_WORKERS = _default_workers()


_LOCAL = threading.local()


def _zstd() -> zstandard.ZstdDecompressor:
    """This thread's zstd decompressor (an instance must not be shared across threads)."""
    decompressor = getattr(_LOCAL, "zstd", None)
    if decompressor is None:
        decompressor = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return decompressor


class _FileCrc:
    """CRC-32 of a file's first ``end`` bytes, computed by a daemon thread while the scan runs
    (reads and zlib release the GIL), so the data-section CRC costs little wall time."""

    def __init__(self, path: str, end: int) -> None:
        self.path, self.end = path, end
        self._value: int | None = None
        self._error: BaseException | None = None
        self._cancelled = False
        self._thread = threading.Thread(target=self._run, name="mcap-data-crc", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            crc, pos = 0, 0
            with open(self.path, "rb") as f:
                while pos < self.end and not self._cancelled:
                    block = f.read(min(self.end - pos, _CRC_BLOCK))
                    if not block:
                        raise DemoTruncatedError(self.path, "the file shrank while being read")
                    crc = zlib.crc32(block, crc)
                    pos += len(block)
            self._value = crc
        except BaseException as err:  # handed to the reader's thread by result()
            self._error = err

    def result(self) -> int:
        self._thread.join()
        if isinstance(self._error, OSError | DemoTruncatedError):
            raise DemoTruncatedError(self.path, f"reading for the data-section CRC: {self._error}")
        if self._error is not None:
            raise self._error
        return self._value  # type: ignore[return-value]

    def cancel(self) -> None:
        self._cancelled = True


@dataclass
class _ChunkJob:
    raw: bytes | memoryview
    compression: str
    usize: int
    crc: int
    where: str


@dataclass
class _Raise:
    error: Exception


@dataclass
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


class Message(NamedTuple):
    channel_id: int
    sequence: int
    log_time: int
    data: memoryview  # the message payload (a view into the chunk's bytes)


@dataclass
class Metadata:
    name: str
    entries: dict[str, str]


@dataclass
class ScanState:
    """What a scan found about the file itself (filled in while it runs)."""

    size: int = 0
    tail_complete: bool = False  # ends with a footer and the closing magic
    data_end: bool = False  # the DataEnd record was reached
    stop_reason: str | None = None  # why the scan stopped early (truncation), if it did
    partial_opcode: int | None = None  # opcode of the record the file ends in, if known
    chunks: int = 0
    skipped_chunks: int = 0
    compressions: set[str] = field(default_factory=set)
    data_end_offset: int | None = None
    data_section_crc: int | None = None  # as stored in the DataEnd record
    data_crc_verified: bool = False  # the data-section CRC was computed and matched
    # chunk offset -> (record length, compression, compressed size, uncompressed size)
    chunk_records: dict[int, tuple[int, str, int, int]] = field(default_factory=dict)
    message_counts: dict[int, int] = field(default_factory=dict)  # channel id -> messages
    declared: dict[tuple[str, int], tuple] = field(default_factory=dict)  # schemas, channels
    summary_checked: bool = False  # the summary's CRC, chunk indexes and counts were checked

    @property
    def truncated(self) -> bool:
        return self.stop_reason is not None


def tail_is_complete(f, size: int) -> bool:
    """Whether a file ends like a finished MCAP file: a Footer record then the magic."""
    if size < 8 + _FOOTER_LEN + 8:
        return False
    f.seek(size - _FOOTER_LEN - 8)
    tail = f.read(_FOOTER_LEN + 8)
    if len(tail) != _FOOTER_LEN + 8 or tail[-8:] != MAGIC:
        return False
    opcode, length = _RECORD.unpack_from(tail, 0)
    return opcode == OP_FOOTER and length == 20


class _Bytes:
    """Bounds-checked little-endian parsing of one record body."""

    __slots__ = ("buf", "pos", "end", "path", "what")

    def __init__(self, buf, pos: int, end: int, path: str, what: str) -> None:
        self.buf, self.pos, self.end, self.path, self.what = buf, pos, end, path, what

    def _need(self, n: int) -> None:
        if n < 0 or self.pos + n > self.end:
            raise DemoCorruptError(
                self.path, f"malformed {self.what}: a field runs past the end of the record"
            )

    def u16(self) -> int:
        self._need(2)
        (v,) = _U16.unpack_from(self.buf, self.pos)
        self.pos += 2
        return v

    def u32(self) -> int:
        self._need(4)
        (v,) = _U32.unpack_from(self.buf, self.pos)
        self.pos += 4
        return v

    def u64(self) -> int:
        self._need(8)
        (v,) = _U64.unpack_from(self.buf, self.pos)
        self.pos += 8
        return v

    def raw(self, n: int) -> bytes:
        self._need(n)
        v = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return v

    def string(self) -> str:
        data = self.raw(self.u32())
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError:
            raise DemoCorruptError(self.path, f"malformed {self.what}: invalid UTF-8") from None

    def string_map(self) -> dict[str, str]:
        n = self.u32()
        self._need(n)
        stop = self.pos + n
        out: dict[str, str] = {}
        while self.pos < stop:
            k = self.string()
            out[k] = self.string()
        if self.pos != stop:
            raise DemoCorruptError(self.path, f"malformed {self.what}: bad map length")
        return out


def _schema(b: _Bytes) -> Schema:
    sid = b.u16()
    name = b.string()
    encoding = b.string()
    data = b.raw(b.u32())
    return Schema(sid, name, encoding, data)


def _channel(b: _Bytes) -> Channel:
    cid = b.u16()
    sid = b.u16()
    topic = b.string()
    encoding = b.string()
    return Channel(cid, sid, topic, encoding, b.string_map())


def parse_chunk_records(
    buf: bytes | memoryview, path: str, where: str, state: ScanState
) -> Iterator[Any]:
    """The Schema, Channel and Message records of a decompressed chunk, in order.

    ``state`` counts the messages of each channel and keeps every schema and channel declared.
    """
    view = memoryview(buf)
    pos, size = 0, len(buf)
    counts = state.message_counts
    unpack_record, unpack_message = _RECORD.unpack_from, _MESSAGE.unpack_from
    while pos < size:
        if size - pos < 9:
            raise DemoCorruptError(path, f"{where}: a record header runs past the chunk's end")
        opcode, length = unpack_record(buf, pos)
        body, end = pos + 9, pos + 9 + length
        if end > size:
            raise DemoCorruptError(path, f"{where}: a record runs past the chunk's end")
        if opcode == OP_MESSAGE:
            if length < 22:
                raise DemoCorruptError(path, f"{where}: message record of {length} bytes")
            cid, seq, log_time, _ = unpack_message(buf, body)
            counts[cid] = counts.get(cid, 0) + 1
            yield Message(cid, seq, log_time, view[body + 22 : end])
        elif opcode == OP_CHANNEL:
            ch = _channel(_Bytes(buf, body, end, path, f"channel record in {where}"))
            state.declared["channel", ch.id] = (
                ch.schema_id,
                ch.topic,
                ch.message_encoding,
                ch.metadata,
            )
            yield ch
        elif opcode == OP_SCHEMA:
            sc = _schema(_Bytes(buf, body, end, path, f"schema record in {where}"))
            state.declared["schema", sc.id] = (sc.name, sc.encoding, sc.data)
            yield sc
        pos = end


class RecordScanner:
    """Stream the records of one MCAP file; see the module docstring.

    Besides each chunk's CRC it checks what the file offers about itself once the scan reaches
    the DataEnd record: the data-section CRC (``data_crc``) and, in a file with a footer, the
    summary (its CRC, that its chunk indexes name exactly the chunks found, and that its
    statistics count the chunks and every channel's messages found).

    Args:
        path: the file.
        f: the file, opened in binary mode (the scanner seeks it).
        wanted: called with the channel ids of a chunk's message indexes; a chunk is read only
            when it returns True (None reads every chunk).
        known_channels: called with a channel id; a chunk mentioning an unknown channel is
            always read (it may declare it).
        validate_crcs: check every chunk's CRC-32 of its uncompressed records.
        data_crc: compute the CRC-32 of the data section (in a thread, from the open on, when
            the footer locates the DataEnd record) and compare it with the DataEnd record's.
        workers: threads that decompress big chunks ahead of parsing (0: none; default: 2 when
            the process may use at least 4 CPUs, else 0).

    ``require_crcs`` (an attribute, set before the first chunk is parsed) makes a CRC field of 0,
    MCAP's "not computed", an error: for files whose writer always computes them.
    """

    def __init__(
        self,
        path: str,
        f,
        *,
        wanted: Callable[[set[int]], bool] | None = None,
        known_channels: Callable[[int], bool] | None = None,
        validate_crcs: bool = True,
        data_crc: bool = True,
        workers: int | None = None,
    ) -> None:
        self.path = path
        self._workers = _WORKERS if workers is None else workers
        self._f = f
        self._wanted = wanted
        self._known = known_channels
        self._validate = validate_crcs
        self.require_crcs = False
        self._data_crc = data_crc
        self._unprotected_seen = False
        self.state = ScanState(size=os.fstat(f.fileno()).st_size)
        self.state.tail_complete = tail_is_complete(f, self.state.size)
        located = self._stored_data_crc() if data_crc else None
        self._crc = None if located is None else _FileCrc(path, located[0])

    def _read(self, pos: int, n: int) -> bytes:
        self._f.seek(pos)
        data = self._f.read(n)
        if len(data) != n:
            raise DemoTruncatedError(self.path, f"the file shrank while being read (at {pos})")
        return data

    def close(self) -> None:
        """Stop the data-section CRC thread (the scan is abandoned)."""
        if self._crc is not None:
            self._crc.cancel()

    def _data_section_crc(self, end: int) -> int:
        """The CRC-32 of the file's first ``end`` bytes (from the thread when it has them)."""
        if self._crc is not None and self._crc.end == end:
            return self._crc.result()
        return _FileCrc(self.path, end).result()

    def _stop(self, reason: str) -> None:
        if self.state.tail_complete:
            raise DemoCorruptError(
                self.path, f"{reason}, yet the file ends with a footer: the file is damaged"
            )
        self.state.stop_reason = reason

    def records(self) -> Iterator[Any]:
        """Yield Metadata, Schema, Channel and Message records until DataEnd (or the end).

        With ``workers``, large chunks are decompressed and CRC-checked by worker threads
        (zstd, lz4 and zlib release the GIL) a few chunks ahead of the one being parsed;
        records, errors and the end of the scan still come in file order. The checks of the
        whole file (data-section CRC, summary) run after the last record.
        """
        depth = _PREFETCH_DEPTH if self._workers else 0
        pending: deque[Any] = deque()
        pool: ThreadPoolExecutor | None = None
        producer = self._top_level()
        try:
            while True:
                try:
                    item = next(producer)
                except StopIteration:
                    break
                except Exception as err:  # raised once the records before it are out
                    pending.append(_Raise(err))
                    break
                if isinstance(item, _ChunkJob) and self._workers and item.usize >= _PREFETCH_MIN:
                    if pool is None:
                        pool = ThreadPoolExecutor(self._workers, thread_name_prefix="mcap-read")
                    pending.append(pool.submit(self._decode, item))
                else:
                    pending.append(item)
                while len(pending) > depth:
                    yield from self._resolve(pending.popleft())
            while pending:
                yield from self._resolve(pending.popleft())
        except BaseException:
            if self._crc is not None:
                self._crc.cancel()
            raise
        finally:
            producer.close()
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        if self.state.data_end:
            self._check_data_section()
            if self.state.tail_complete:
                self._check_summary()

    def _resolve(self, item: Any) -> Iterator[Any]:
        if isinstance(item, Future | _ChunkJob):
            data, job = item.result() if isinstance(item, Future) else self._decode(item)
            if job.crc == 0 and self._validate:
                self._unprotected(job.where)
            yield from parse_chunk_records(data, self.path, job.where, self.state)
        elif isinstance(item, _Raise):
            raise item.error
        else:
            yield item

    def _unprotected(self, where: str) -> None:
        """A chunk without CRC: an error where CRCs are required, else check the whole data
        section now (before its records are used), or warn once if the file has no CRC for it."""
        if self.require_crcs:
            raise DemoCorruptError(
                self.path,
                f"{where} has no CRC (0), but this file's writer computes one for every chunk: "
                "the chunk's CRC field was damaged",
            )
        if self._unprotected_seen:
            return
        self._unprotected_seen = True
        stored = self._stored_data_crc()
        if stored:
            crc = self._data_section_crc(stored[0])
            if crc != stored[1]:
                raise self._data_crc_error(stored[1], crc)
        else:
            warnings.warn(
                f"{self.path}: {where} has no CRC and the file has no data-section CRC: its "
                "content cannot be verified",
                DemoIntegrityWarning,
                stacklevel=4,
            )

    def _stored_data_crc(self) -> tuple[int, int] | None:
        """(offset, CRC) of the DataEnd record located from the footer, if it has a CRC."""
        if not self.state.tail_complete:
            return None
        footer_at = self.state.size - 8 - _FOOTER_LEN
        _, _, summary_start, _, _ = _FOOTER.unpack(self._read(footer_at, _FOOTER_LEN))
        at = (summary_start or footer_at) - _DATA_END_LEN
        if not 8 <= at <= footer_at - _DATA_END_LEN:  # a damaged footer: found by the scan
            return None
        opcode, length, crc = struct.unpack("<BQI", self._read(at, _DATA_END_LEN))
        return (at, crc) if opcode == OP_DATA_END and length == 4 and crc else None

    def _data_crc_error(self, stored: int, computed: int) -> DemoCorruptError:
        return DemoCorruptError(
            self.path,
            f"data-section CRC mismatch: the DataEnd record says {stored:#010x}, the bytes "
            f"before it give {computed:#010x} (the file is damaged)",
        )

    def _check_data_section(self) -> None:
        st = self.state
        if st.data_section_crc == 0:
            if self.require_crcs:
                raise DemoCorruptError(
                    self.path,
                    "the DataEnd record's CRC is 0, but this file's writer computes it: the "
                    "record was damaged",
                )
            return
        if self._data_crc:
            crc = self._data_section_crc(st.data_end_offset)  # type: ignore[arg-type]
            if crc != st.data_section_crc:
                raise self._data_crc_error(st.data_section_crc, crc)  # type: ignore[arg-type]
            st.data_crc_verified = True

    def _check_summary(self) -> None:
        """The summary agrees with the data section: CRC, chunk indexes, statistics."""
        st, path = self.state, self.path
        footer_at = st.size - 8 - _FOOTER_LEN
        footer = self._read(footer_at, _FOOTER_LEN)
        _, _, start, _, stored_crc = _FOOTER.unpack(footer)
        data_end = st.data_end_offset + _DATA_END_LEN  # type: ignore[operator]
        if start == 0:
            if self.require_crcs:
                raise DemoCorruptError(path, "the footer points to no summary: it was damaged")
            return
        if start != data_end:
            raise DemoCorruptError(
                path,
                f"the footer says the summary starts at byte {start}, but the data section ends "
                f"at byte {data_end}",
            )
        summary = self._read(start, footer_at - start)
        if stored_crc == 0 and self.require_crcs:
            raise DemoCorruptError(path, "the footer's summary CRC is 0: the footer was damaged")
        if stored_crc:
            crc = zlib.crc32(footer[:-4], zlib.crc32(summary))
            if crc != stored_crc:
                raise DemoCorruptError(
                    path,
                    f"summary CRC mismatch: stored {stored_crc:#010x}, computed {crc:#010x}",
                )
        indexed: dict[int, tuple[int, str, int, int]] = {}
        declared: dict[tuple[str, int], tuple] = {}
        stats: records.Statistics | None = None
        pos = 0
        while pos < len(summary):
            if len(summary) - pos < 9:
                raise DemoCorruptError(path, "malformed summary: a record header is cut")
            opcode, length = _RECORD.unpack_from(summary, pos)
            body = summary[pos + 9 : pos + 9 + length]
            if len(body) != length:
                raise DemoCorruptError(path, f"malformed summary record at {start + pos}")
            kind = _SUMMARY_RECORDS.get(opcode)
            if kind is not None:  # parsed by the mcap package
                try:
                    record = kind.read(ReadDataStream(io.BytesIO(body)))
                except (McapError, struct.error, UnicodeDecodeError) as err:
                    raise DemoCorruptError(
                        path, f"malformed summary record at {start + pos}: {err!r}"
                    ) from None
                if isinstance(record, records.ChunkIndex):
                    indexed[record.chunk_start_offset] = (
                        record.chunk_length,
                        record.compression,
                        record.compressed_size,
                        record.uncompressed_size,
                    )
                elif isinstance(record, records.Schema):
                    declared["schema", record.id] = (record.name, record.encoding, record.data)
                elif isinstance(record, records.Channel):
                    declared["channel", record.id] = (
                        record.schema_id,
                        record.topic,
                        record.message_encoding,
                        record.metadata,
                    )
                else:
                    stats = record
            pos += 9 + length
        if indexed != st.chunk_records:
            found, listed = set(st.chunk_records.items()), set(indexed.items())
            raise DemoCorruptError(
                path,
                f"the summary indexes {len(indexed)} chunks, the data section holds "
                f"{len(st.chunk_records)}: chunks (offset, (length, compression, sizes)) not in "
                f"the summary {sorted(found - listed)[:3]}, indexed but not found "
                f"{sorted(listed - found)[:3]}",
            )
        for what, value in declared.items():  # (ones no message used may be absent from data)
            if what in st.declared and st.declared[what] != value:
                raise DemoCorruptError(
                    path,
                    f"the summary's {what[0]} {what[1]} differs from the data section's "
                    f"({value} there, {st.declared[what]} here)",
                )
        if stats is not None:
            messages, chunks = stats.message_count, stats.chunk_count
            per_channel = stats.channel_message_counts
            found_counts = {c: n for c, n in st.message_counts.items() if n}
            listed_counts = {c: n for c, n in per_channel.items() if n}
            if chunks != len(st.chunk_records) or listed_counts != found_counts:
                raise DemoCorruptError(
                    path,
                    f"the summary's statistics ({chunks} chunks, messages per channel "
                    f"{listed_counts}) disagree with the data section ({len(st.chunk_records)} "
                    f"chunks, {found_counts})",
                )
            if messages != sum(found_counts.values()):
                raise DemoCorruptError(
                    path,
                    f"the summary counts {messages} messages, the data section holds "
                    f"{sum(found_counts.values())}",
                )
        st.summary_checked = True

    def _top_level(self) -> Iterator[Any]:
        """Top-level records in order; chunks as jobs (read, not yet decompressed)."""
        st, path = self.state, self.path
        size = st.size
        if size == 0:
            raise NotADemoFileError(path, "the file is empty (not an MCAP file)")
        head = self._read(0, min(8, size))
        if head != MAGIC[: len(head)]:
            raise NotADemoFileError(path, f"not an MCAP file (it starts with {head!r})")
        if size < 8:
            raise DemoTruncatedError(path, f"the file is {size} bytes long: it ends in the magic")
        pos, first = 8, True
        while True:
            if pos == size:
                self._stop(f"the file ends at byte {size} without a DataEnd record")
                return
            if size - pos < 9:
                st.partial_opcode = self._read(pos, 1)[0]
                self._stop(f"the file ends inside a record header at byte {pos}")
                return
            opcode, length = _RECORD.unpack(self._read(pos, 9))
            end = pos + 9 + length
            if end > size:
                st.partial_opcode = opcode
                self._stop(
                    f"a record at byte {pos} (opcode {opcode:#04x}) needs {length} bytes but "
                    f"the file ends at byte {size}"
                )
                return
            if first:
                if opcode != OP_HEADER:
                    raise NotADemoFileError(
                        path, f"the first MCAP record has opcode {opcode:#04x}, not a Header"
                    )
                first = False
            elif opcode == OP_CHUNK:
                job = self._chunk(pos, length, end)
                if job is not None:
                    yield job
            elif opcode == OP_METADATA:
                b = _Bytes(self._read(pos, 9 + length), 9, 9 + length, path, f"metadata at {pos}")
                yield Metadata(b.string(), b.string_map())
            elif opcode in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                record = self._read(pos, 9 + length)
                yield from parse_chunk_records(record, path, f"byte {pos}", st)
            elif opcode == OP_DATA_END:
                if length < 4:
                    raise DemoCorruptError(path, f"DataEnd record at byte {pos} is too short")
                st.data_end = True
                st.data_end_offset = pos
                (st.data_section_crc,) = _U32.unpack(self._read(pos + 9, 4))
                if not st.tail_complete:
                    self._stop("the summary and footer after the data section are missing")
                return
            elif opcode == OP_FOOTER:
                raise DemoCorruptError(path, f"a Footer at byte {pos} before the DataEnd record")
            pos = end

    def _index_counts(self, pos: int) -> dict[int, int] | None:
        """Messages per channel in the MessageIndex records after a chunk (None if unusable)."""
        counts: dict[int, int] = {}
        size = self.state.size
        while pos + 15 <= size:
            head = self._read(pos, 15)
            opcode, length = _RECORD.unpack_from(head, 0)
            if opcode != OP_MESSAGE_INDEX:
                break
            cid, entries = struct.unpack_from("<HI", head, 9)
            if length != 6 + entries or entries % 16 or pos + 9 + length > size:
                return None
            counts[cid] = counts.get(cid, 0) + entries // 16
            pos += 9 + length
        return counts or None

    def _chunk(self, pos: int, length: int, end: int) -> _ChunkJob | None:
        path, st = self.path, self.state
        where = f"chunk at byte {pos}"
        if length < 40:
            raise DemoCorruptError(path, f"{where} is too short ({length} bytes)")
        head = self._read(pos + 9, min(length, 40 + 64))
        _, _, usize, crc, clen = _CHUNK_FIXED.unpack_from(head, 0)
        if 40 + clen > length:
            raise DemoCorruptError(path, f"{where}: malformed compression field")
        if clen > 64:
            raise DemoCorruptError(path, f"{where}: compression name of {clen} bytes")
        try:
            compression = head[32 : 32 + clen].decode("ascii")
        except UnicodeDecodeError:
            raise DemoCorruptError(path, f"{where}: malformed compression name") from None
        (rlen,) = _U64.unpack_from(head, 32 + clen)
        data_at = 9 + 40 + clen
        if 40 + clen + rlen > length:
            raise DemoCorruptError(path, f"{where}: its records run past the record's end")
        st.chunks += 1
        st.chunk_records[pos] = (9 + length, compression, rlen, usize)
        st.compressions.add(compression or "none")
        if self._wanted is not None:
            counts = self._index_counts(end)
            known = self._known or (lambda cid: True)
            if (
                counts is not None
                and all(known(c) for c in counts)
                and not self._wanted(set(counts))
            ):
                st.skipped_chunks += 1
                for cid, n in counts.items():
                    st.message_counts[cid] = st.message_counts.get(cid, 0) + n
                return None
        if usize > _MAX_CHUNK:
            raise DemoCorruptError(path, f"{where} claims {usize} uncompressed bytes")
        record = memoryview(self._read(pos, 9 + length))
        return _ChunkJob(record[data_at : data_at + rlen], compression, usize, crc, where)

    def _decode(self, job: _ChunkJob) -> tuple[bytes | memoryview, _ChunkJob]:
        """Decompress and CRC-check a chunk's records (runs in a worker thread for big ones)."""
        data = self._decompress(job.raw, job.compression, job.usize, job.where)
        if self._validate and job.crc != 0:
            actual = zlib.crc32(data)
            if actual != job.crc:
                raise DemoCorruptError(
                    self.path,
                    f"CRC mismatch in {job.where}: stored {job.crc:#010x}, computed "
                    f"{actual:#010x} (the file is damaged)",
                )
        return data, job

    def _decompress(
        self, raw: bytes | memoryview, compression: str, usize: int, where: str
    ) -> bytes | memoryview:
        path = self.path
        try:
            if compression == "":
                data = raw
            elif compression == "zstd":
                declared = zstandard.frame_content_size(raw)
                if declared not in (-1, usize):
                    raise DemoCorruptError(
                        path, f"{where}: zstd frame holds {declared} bytes, chunk says {usize}"
                    )
                data = _zstd().decompress(raw, max_output_size=usize)
            elif compression == "lz4":
                declared = lz4.frame.get_frame_info(raw).get("content_size") or 0
                if declared not in (0, usize):
                    raise DemoCorruptError(
                        path, f"{where}: lz4 frame holds {declared} bytes, chunk says {usize}"
                    )
                data = lz4.frame.decompress(raw)
            else:
                raise DemoCorruptError(path, f"{where}: unknown compression {compression!r}")
        except DemoCorruptError:
            raise
        except (zstandard.ZstdError, RuntimeError, ValueError, MemoryError, OverflowError) as err:
            raise DemoCorruptError(
                path, f"{where}: {compression} data cannot be decompressed ({err})"
            ) from None
        if len(data) != usize:
            raise DemoCorruptError(
                path, f"{where}: {len(data)} bytes after decompression, the chunk says {usize}"
            )
        return data

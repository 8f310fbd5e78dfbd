"""A bounds-checked, streaming reader of MCAP records (the part of MCAP this format uses).

It reads the data section front to back without the summary, so it also reads files whose
writer died. Every length is checked against the bytes that exist before anything is allocated,
so a damaged file ends in a :class:`~infogail_trl.data.errors.DemoFormatError`, never in a hang,
a huge allocation or a foreign exception. Chunks whose message indexes show that none of their
channels is wanted are skipped without being read.
"""

from __future__ import annotations

import os
import struct
import threading
import zlib
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import lz4.frame
import zstandard

from infogail_trl.data.errors import DemoCorruptError, DemoTruncatedError, NotADemoFileError

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_METADATA = 0x0C
OP_DATA_END = 0x0F

_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_CHUNK_FIXED = struct.Struct("<QQQII")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_FOOTER_LEN = 9 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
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


@dataclass
class _ChunkJob:
    raw: bytes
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
    data_section_crc: int | None = None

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


def parse_chunk_records(buf: bytes, path: str, where: str) -> Iterator[Any]:
    """The Schema, Channel and Message records of a decompressed chunk, in order."""
    view = memoryview(buf)
    pos, size = 0, len(buf)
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
            yield Message(cid, seq, log_time, view[body + 22 : end])
        elif opcode == OP_CHANNEL:
            yield _channel(_Bytes(buf, body, end, path, f"channel record in {where}"))
        elif opcode == OP_SCHEMA:
            yield _schema(_Bytes(buf, body, end, path, f"schema record in {where}"))
        pos = end


class RecordScanner:
    """Stream the records of one MCAP file; see the module docstring.

    Args:
        path: the file.
        f: the file, opened in binary mode (the scanner seeks it).
        wanted: called with the channel ids of a chunk's message indexes; a chunk is read only
            when it returns True (None reads every chunk).
        known_channels: called with a channel id; a chunk mentioning an unknown channel is
            always read (it may declare it).
        validate_crcs: check every chunk's CRC-32 of its uncompressed records.
        workers: threads that decompress big chunks ahead of parsing (0: none; default: 2 when
            the process may use at least 4 CPUs, else 0).
    """

    def __init__(
        self,
        path: str,
        f,
        *,
        wanted: Callable[[set[int]], bool] | None = None,
        known_channels: Callable[[int], bool] | None = None,
        validate_crcs: bool = True,
        workers: int | None = None,
    ) -> None:
        self.path = path
        self._workers = _WORKERS if workers is None else workers
        self._f = f
        self._wanted = wanted
        self._known = known_channels
        self._validate = validate_crcs
        self.state = ScanState(size=os.fstat(f.fileno()).st_size)
        self.state.tail_complete = tail_is_complete(f, self.state.size)

    def _read(self, pos: int, n: int) -> bytes:
        self._f.seek(pos)
        data = self._f.read(n)
        if len(data) != n:
            raise DemoTruncatedError(self.path, f"the file shrank while being read (at {pos})")
        return data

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
        records, errors and the end of the scan still come in file order.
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
        finally:
            producer.close()
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)

    def _resolve(self, item: Any) -> Iterator[Any]:
        if isinstance(item, Future):
            data, where = item.result()
            yield from parse_chunk_records(data, self.path, where)
        elif isinstance(item, _ChunkJob):
            yield from parse_chunk_records(self._decode(item)[0], self.path, item.where)
        elif isinstance(item, _Raise):
            raise item.error
        else:
            yield item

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
                b = _Bytes(self._read(pos + 9, length), 0, length, path, f"metadata at {pos}")
                yield Metadata(b.string(), b.string_map())
            elif opcode in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                yield from parse_chunk_records(self._read(pos, 9 + length), path, f"byte {pos}")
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

    def _index_channels(self, pos: int) -> set[int] | None:
        """Channel ids of the MessageIndex records that follow a chunk (None if unusable)."""
        ids: set[int] = set()
        size = self.state.size
        while pos + 11 <= size:
            head = self._read(pos, 11)
            opcode, length = _RECORD.unpack_from(head, 0)
            if opcode != OP_MESSAGE_INDEX:
                break
            if length < 6 or pos + 9 + length > size:
                return None
            ids.add(_U16.unpack_from(head, 9)[0])
            pos += 9 + length
        return ids or None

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
        data_at = pos + 9 + 40 + clen
        if 40 + clen + rlen > length:
            raise DemoCorruptError(path, f"{where}: its records run past the record's end")
        st.chunks += 1
        st.compressions.add(compression or "none")
        if self._wanted is not None:
            ids = self._index_channels(end)
            known = self._known or (lambda cid: True)
            if ids is not None and all(known(c) for c in ids) and not self._wanted(ids):
                st.skipped_chunks += 1
                return None
        if usize > _MAX_CHUNK:
            raise DemoCorruptError(path, f"{where} claims {usize} uncompressed bytes")
        return _ChunkJob(self._read(data_at, rlen), compression, usize, crc, where)

    def _decode(self, job: _ChunkJob) -> tuple[bytes, str]:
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
        return data, job.where

    def _decompress(self, raw: bytes, compression: str, usize: int, where: str) -> bytes:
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

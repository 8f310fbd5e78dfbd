"""Damaged files never give wrong data: seeded fuzz of version-1 and version-2 files.

Strategies: chunk deletion and duplication, whole episodes deleted, zeroed ranges (CRC fields
included, with and without a changed payload byte), channel, schema and metadata edits (valid
CRCs: a program rewrote the file), splices of two files, truncation at record boundaries, byte
flips. The only allowed outcomes: the project's error naming the file (or ``OSError`` naming a
missing path), or episodes equal to the originals, all of them without a warning or fewer with
one. Every case runs under a time bound, so a hang fails.

``INFOGAIL_FUZZ_CASES`` sets the number of random cases (default 300; ``INFOGAIL_FUZZ_SEED``
the seed); ``INFOGAIL_FUZZ_REPORT`` names a JSON file that receives the outcome counts.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import struct
import time
import warnings
import zlib
from collections import Counter
from dataclasses import dataclass

import lz4.frame
import pytest
import torch
import zstandard
from tensordict import TensorDict
from test_demo_errors import _episode, _rewrite

from infogail_trl.data import (
    DemoCorruptError,
    DemoFormatError,
    DemoIntegrityWarning,
    DemoSchemaError,
    DemoTruncatedWarning,
    DemoWriter,
    demo_info,
    iter_episodes,
    load_demos,
)
from infogail_trl.data.format import PAYLOAD_HEADER, READABLE_VERSIONS, metadata_checksum

CASES = int(os.environ.get("INFOGAIL_FUZZ_CASES", "300"))
SEED = int(os.environ.get("INFOGAIL_FUZZ_SEED", "7"))
TIME_BOUND_S = 10.0
_CHUNK, _MESSAGE_INDEX, _DATA_END, _FOOTER = 0x06, 0x07, 0x0F, 0x02
_EVENT = re.compile(rb'"episode":(\d+),"event":"(start|end|abort)"')


@dataclass
class Base:
    """An undamaged file: its bytes and the episodes it holds (by index in the file)."""

    name: str
    data: bytes
    episodes: dict[int, TensorDict]


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of the top-level MCAP records, up to the first broken one."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + length > len(data):
            break
        out.append((opcode, pos, pos + 9 + length))
        pos += 9 + length
        if opcode == _FOOTER:
            break
    return out


def chunk_groups(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of every chunk with the MessageIndex records after it."""
    groups: list[list[int]] = []
    for opcode, start, end in records(data):
        if opcode == _CHUNK:
            groups.append([start, end])
        elif opcode == _MESSAGE_INDEX and groups and groups[-1][1] == start:
            groups[-1][1] = end
    return [(a, b) for a, b in groups]


def chunk_records(data: bytes, start: int) -> bytes:
    """The decompressed records of the chunk at ``start``."""
    (clen,) = struct.unpack_from("<I", data, start + 9 + 28)
    compression = data[start + 9 + 32 : start + 9 + 32 + clen]
    (rlen,) = struct.unpack_from("<Q", data, start + 9 + 32 + clen)
    raw = data[start + 9 + 40 + clen : start + 9 + 40 + clen + rlen]
    if compression == b"zstd":
        return zstandard.ZstdDecompressor().decompress(raw, max_output_size=1 << 26)
    if compression == b"lz4":
        return lz4.frame.decompress(raw)
    return raw


def episode_groups(data: bytes) -> dict[int, tuple[int, int]]:
    """Episode index -> (start, end) bytes from its start chunk to its end (or abort) chunk."""
    out: dict[int, list[int]] = {}
    for start, end in chunk_groups(data):
        for index, event in _EVENT.findall(chunk_records(data, start)):
            if event == b"start":
                out[int(index)] = [start, end]
            elif int(index) in out:
                out[int(index)][1] = end
    return {k: (a, b) for k, (a, b) in out.items()}


def _same_episode(got: TensorDict, want: TensorDict) -> bool:
    keys = {k for k in got.keys(include_nested=True, leaves_only=True)} - {"episode", "step"}
    if keys != set(want.keys(include_nested=True, leaves_only=True)):
        return False
    return all(
        got.get(k).dtype == v.dtype
        and got.get(k).shape == v.shape
        and torch.equal(got.get(k).view(torch.uint8), v.view(torch.uint8))
        for k, v in want.items(include_nested=True, leaves_only=True)
    )


def _write_base(path, name: str, *, version: int, compression: str, rng: random.Random) -> Base:
    kept: dict[int, TensorDict] = {}
    with DemoWriter(path, compression=compression, chunk_size=300, format_version=version) as w:
        for i in range(5):
            td = _episode(rng.randint(2, 5), 10 * version + i)
            if name.endswith("gaps") and i == 1:  # begun and discarded: an index gap
                w.begin_episode()
                w.discard_episode()
            if name.endswith("gaps") and i == 3:  # aborted after two steps
                for step in td[:2].unbind(0):
                    w.add_step(step)
                w.discard_episode()
                continue
            kept[w.write_episode(td)] = td
    return Base(name, path.read_bytes(), kept)


@pytest.fixture(scope="module")
def bases(tmp_path_factory) -> list[Base]:
    folder = tmp_path_factory.mktemp("fuzz_bases")
    rng = random.Random(SEED)
    out = []
    for version in READABLE_VERSIONS:
        for compression in ("zstd", "lz4", "none"):
            name = f"v{version}-{compression}" + ("-gaps" if compression == "lz4" else "")
            path = folder / f"{name}.mcap"
            base = _write_base(path, name, version=version, compression=compression, rng=rng)
            assert read_case(path, "load", base) == ("full", ""), f"{name} does not load"
            out.append(base)
    return out


# ---------------------------------------------------------------------------- strategies
def _flip(rng, data: bytearray, base, bases, tmp) -> str:
    for _ in range(rng.randint(1, 3)):
        data[rng.randrange(len(data))] ^= rng.randint(1, 255)
    return "flip"


def _cut(rng, data: bytearray, base, bases, tmp) -> str:
    recs = records(bytes(data))
    at = rng.choice(recs)[rng.choice((1, 2))] + rng.choice((0, 0, 0, -1, 1, 9))
    del data[max(0, min(at, len(data) - 1)) :]
    return "cut at a record boundary"


def _zero_range(rng, data: bytearray, base, bases, tmp) -> str:
    at, n = rng.randrange(len(data)), rng.randint(1, 64)
    data[at : at + n] = bytes(len(data[at : at + n]))
    return "zeroed range"


def _zero_crc(rng, data: bytearray, base, bases, tmp) -> str:
    """Zero a CRC field (chunk, DataEnd or footer), often with a changed byte it covered."""
    recs = records(bytes(data))
    kind = rng.choice(["chunk", "chunk", "data_end", "footer"])
    if kind == "chunk":
        _, start, end = rng.choice([r for r in recs if r[0] == _CHUNK])
        data[start + 9 + 24 : start + 9 + 28] = bytes(4)
        (clen,) = struct.unpack_from("<I", data, start + 9 + 28)
        payload = start + 9 + 40 + clen
    elif kind == "data_end":
        _, start, end = next(r for r in recs if r[0] == _DATA_END)
        data[start + 9 : start + 13] = bytes(4)
        payload, end = 8, start
    else:
        _, start, end = recs[-1]
        data[end - 4 : end] = bytes(4)
        payload, end = next(r for r in recs if r[0] == _DATA_END)[2], start
    if rng.random() < 0.8 and end > payload:
        data[rng.randrange(payload, end)] ^= 1 << rng.randrange(8)
    return f"zeroed {kind} CRC"


def _delete_chunks(rng, data: bytearray, base, bases, tmp) -> str:
    groups = chunk_groups(bytes(data))
    i = rng.randrange(len(groups))
    j = min(len(groups), i + rng.randint(1, 3))
    del data[groups[i][0] : groups[j - 1][1]]
    return "deleted chunks"


def _duplicate_chunks(rng, data: bytearray, base, bases, tmp) -> str:
    groups = chunk_groups(bytes(data))
    a, b = rng.choice(groups)
    copy = bytes(data[a:b])
    at = rng.choice([g[rng.randrange(2)] for g in groups])
    data[at:at] = copy
    return "duplicated chunk"


def _delete_episodes(rng, data: bytearray, base, bases, tmp) -> str:
    spans = sorted(episode_groups(bytes(data)).values())
    i = rng.randrange(len(spans))
    j = min(len(spans), i + rng.randint(1, 2))
    del data[spans[i][0] : spans[j - 1][1]]
    return "deleted whole episodes"


def _splice(rng, data: bytearray, base, bases, tmp) -> str:
    other = rng.choice(bases).data
    head = rng.choice(records(bytes(data)))[1]
    tail = rng.choice(records(other))[1]
    data[head:] = other[tail:]
    return "splice"


def _edit_by_rewrite(rng, data: bytearray, base, bases, tmp) -> str:
    """Rewrite the file with one declaration changed (valid CRCs: another program did it)."""
    src, dst = tmp / "rewrite-src.mcap", tmp / "rewrite-dst.mcap"
    src.write_bytes(bytes(data))
    what = rng.choice(["key", "key", "topic", "dtype", "shape", "layout", "metadata", "schema"])
    keys = ['["observation"]', '["action"]', '["renamed"]', '["next","done"]', '["pixels"]']
    target = rng.choice(["/infogail/data/observation", "/infogail/data/action"])

    def channel(topic, meta):
        if topic == target or (what == "layout" and "layout" in meta):
            if what == "key":
                meta["key"] = rng.choice(keys)
            elif what == "dtype":
                meta["dtype"] = rng.choice(["int32", "float64", "uint8", "bfloat16"])
            elif what == "shape":
                meta["shape"] = rng.choice(["[4]", "[2]", "[1]", "[]", "[2,2]"])
            elif what == "layout":
                meta["layout"] = rng.choice(["HWC", "HW", "CHW"])
        return meta

    def metadata(entries):
        name = rng.choice(["step_duration_ns", "project", "mode_names"])
        entries[name] = rng.choice(['"x"', "1", "50000000", "null"])
        if rng.random() < 0.7:
            entries["crc32"] = metadata_checksum(entries)
        return entries

    def schema(name, encoding, blob):
        if rng.random() < 0.5 and len(blob) > 4:
            at = rng.randrange(len(blob))
            return name, encoding, blob[:at] + bytes([blob[at] ^ 0x20]) + blob[at + 1 :]
        return (name + "X" if rng.random() < 0.5 else name), encoding, blob

    def topic(old):
        return old.replace("observation", "renamed") if old == target else old

    _rewrite(
        src,
        dst,
        channel=channel if what in ("key", "dtype", "shape", "layout") else None,
        metadata=metadata if what == "metadata" else None,
        schema=schema if what == "schema" else None,
        topic=topic if what == "topic" else None,
    )
    data[:] = dst.read_bytes()
    return f"rewritten with {what} edited"


STRATEGIES = [
    _flip,
    _cut,
    _zero_range,
    _zero_crc,
    _zero_crc,
    _delete_chunks,
    _duplicate_chunks,
    _delete_episodes,
    _delete_episodes,
    _splice,
    _edit_by_rewrite,
    _edit_by_rewrite,
]


def _damage(rng, data: bytearray, base, bases, tmp, *, again: bool = False) -> str:
    """Apply a random strategy (a byte flip where the file lacks what it needs). A second damage
    is never a rewrite: rewriting a damaged file gives its damage valid CRCs (a different file,
    not a damaged one)."""
    strategy = rng.choice([s for s in STRATEGIES if not (again and s is _edit_by_rewrite)])
    try:
        return strategy(rng, data, base, bases, tmp)
    except Exception:  # the file lacks what the strategy needs (no DataEnd left, say)
        return _flip(rng, data, base, bases, tmp)


# ---------------------------------------------------------------------------- oracle
class _Timeout(Exception):
    pass


def _alarm(signum, frame):
    raise _Timeout


def read_case(path, api: str, base: Base) -> tuple[str, str]:
    """Read a damaged file with one API; returns (outcome, detail), outcome in error / full /
    partial, or fails the test on wrong data, a foreign exception or a silent loss."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            if api == "iter":
                got = list(iter_episodes(path))
            elif api == "load":
                flat = load_demos(path)
                got = [flat[flat["episode"] == e] for e in flat["episode"].unique()]
            else:
                info = demo_info(path, verify=api == "verify")
                lengths = [base.episodes[i].batch_size[0] for i in sorted(base.episodes)]
                assert info.lengths == lengths[: len(info.lengths)], "demo_info: wrong lengths"
                if info.episodes < len(lengths):
                    assert info.truncated, "demo_info: episodes missing from an untruncated file"
                    return "partial", "truncated"
                return "full", ""
        except DemoFormatError as err:
            assert str(path) in str(err), f"the error does not name the file: {err}"
            return "error", type(err).__name__
        except OSError as err:
            assert str(path) in str(err), f"an OSError that names no path: {err}"
            return "error", "OSError"
    warned = [
        w for w in caught if issubclass(w.category, DemoTruncatedWarning | DemoIntegrityWarning)
    ]
    indices = []
    for ep in got:
        index = int(ep["episode"][0])
        indices.append(index)
        assert index in base.episodes, f"episode {index} was never written"
        assert ep["step"].tolist() == list(range(ep.batch_size[0])), "steps out of order"
        assert _same_episode(ep, base.episodes[index]), f"WRONG DATA in episode {index}"
    assert indices == sorted(set(indices)), f"episodes repeated or out of order: {indices}"
    if len(got) == len(base.episodes):
        return "full", ""
    assert warned, f"{len(got)} of {len(base.episodes)} episodes and no warning"
    return "partial", warned[0].category.__name__


@pytest.mark.skipif(not hasattr(signal, "SIGALRM"), reason="needs SIGALRM for the time bound")
def test_fuzz_never_returns_wrong_data(bases, tmp_path):
    rng = random.Random(SEED)
    case_path = tmp_path / "case.mcap"
    outcomes: Counter = Counter()
    by_strategy: Counter = Counter()
    old = signal.signal(signal.SIGALRM, _alarm)
    started = time.perf_counter()
    try:
        for case in range(CASES):
            base = bases[case % len(bases)]
            data = bytearray(base.data)
            what = _damage(rng, data, base, bases, tmp_path)
            if rng.random() < 0.1:  # a second damage
                what += " + " + _damage(rng, data, base, bases, tmp_path, again=True)
            case_path.write_bytes(bytes(data))
            api = rng.choice(["iter", "load", "load", "info", "verify"])
            where = f"case {case} ({base.name}: {what}; {api})"
            signal.setitimer(signal.ITIMER_REAL, TIME_BOUND_S)
            t0 = time.perf_counter()
            try:
                outcome, detail = read_case(case_path, api, base)
            except _Timeout:
                pytest.fail(f"{where}: no answer within {TIME_BOUND_S} s")
            except AssertionError as err:
                pytest.fail(f"{where}: {err}")
            except Exception as err:  # a foreign exception: never allowed
                pytest.fail(f"{where}: {type(err).__name__}: {err}")
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            assert time.perf_counter() - t0 < TIME_BOUND_S, where
            outcomes[outcome] += 1
            outcomes[f"{base.name.split('-')[0]} {outcome}"] += 1
            by_strategy[f"{what.split(' + ')[0]}: {outcome}"] += 1
    finally:
        signal.signal(signal.SIGALRM, old)
    report = os.environ.get("INFOGAIL_FUZZ_REPORT")
    if report:
        with open(report, "w") as f:
            json.dump(
                {
                    "cases": CASES,
                    "seed": SEED,
                    "seconds": round(time.perf_counter() - started, 1),
                    "outcomes": dict(outcomes),
                    "by_strategy": dict(sorted(by_strategy.items())),
                },
                f,
                indent=1,
            )
    for version in READABLE_VERSIONS:  # damage that reading survives, in every version
        assert outcomes[f"v{version} full"] + outcomes[f"v{version} partial"] > 0, outcomes
    assert outcomes["error"] > CASES // 5, outcomes


# ---------------------------------------------------------------------------- the cases
def _v1_file(tmp_path, name="base.mcap", **kwargs) -> tuple[bytes, list[TensorDict]]:
    """A version-1 file, uncompressed, of five episodes with an observation of 17.0 each."""
    episodes = []
    for i in range(5):
        td = _episode(4, i)
        td["observation"][2, 1] = 17.0
        episodes.append(td)
    path = tmp_path / name
    with DemoWriter(path, compression="none", chunk_size=400, format_version=1, **kwargs) as w:
        for td in episodes:
            w.write_episode(td)
    return path.read_bytes(), episodes


def test_zeroed_chunk_crc_and_a_changed_byte_is_an_error(tmp_path):
    data, _ = _v1_file(tmp_path)
    bad = bytearray(data)
    seventeen = struct.pack("<f", 17.0)
    at = bad.index(seventeen)
    chunk = max(start for op, start, _ in records(data) if op == _CHUNK and start < at)
    bad[chunk + 9 + 24 : chunk + 9 + 28] = bytes(4)  # MCAP: 0 means "no CRC computed"
    bad[at + 3] ^= 0x40  # 17.0 -> 4.99e-38
    path = tmp_path / "zero-crc.mcap"
    path.write_bytes(bytes(bad))
    for read in (load_demos, lambda p: list(iter_episodes(p))):
        with pytest.raises(DemoCorruptError, match=r"zero-crc\.mcap: chunk at byte \d+ has no CRC"):
            read(path)
    bad[chunk + 9 + 24 : chunk + 9 + 28] = data[chunk + 9 + 24 : chunk + 9 + 28]
    path.write_bytes(bytes(bad))  # the CRC left alone: a plain mismatch
    with pytest.raises(DemoCorruptError, match="CRC mismatch in chunk"):
        load_demos(path)


def test_channel_key_edited_with_the_topic_left_alone(tmp_path):
    data, _ = _v1_file(tmp_path)
    src, bad = tmp_path / "src.mcap", tmp_path / "key.mcap"
    src.write_bytes(data)

    def rename(topic, meta):
        if topic == "/infogail/data/observation":
            meta["key"] = '["renamed"]'
        return meta

    _rewrite(src, bad, channel=rename)
    with pytest.raises(DemoSchemaError, match=r"key\.mcap: channel \d+: its metadata key"):
        load_demos(bad)


@pytest.mark.parametrize("footer", [True, False], ids=["finished", "truncated"])
def test_episodes_deleted_from_the_middle_are_reported(tmp_path, footer):
    data, episodes = _v1_file(tmp_path)
    spans = episode_groups(data)
    bad = bytearray(data)
    del bad[spans[1][0] : spans[2][1]]  # episodes 1 and 2, every chunk of them
    if not footer:
        del bad[chunk_groups(bytes(bad))[-1][0] + 20 :]  # cut inside the last chunk
    path = tmp_path / "gap.mcap"
    path.write_bytes(bytes(bad))
    with pytest.raises(DemoCorruptError, match=r"gap\.mcap: .*episode 3 .*missing"):
        load_demos(path)


def test_foreign_gaps_warn_and_foreign_crcless_chunks_are_checked(tmp_path):
    """Files of other programs: an index gap warns; a chunk without CRC is checked through the
    data-section CRC (and warns where the file has none)."""
    data, episodes = _v1_file(tmp_path, image_keys=())
    src = tmp_path / "src.mcap"
    src.write_bytes(data)

    def foreign(entries):
        del entries["project"]
        entries["crc32"] = metadata_checksum(entries)
        return entries

    def drop_episode_2(topic, payload):
        if topic == "/infogail/episode":
            return None if b'"episode":2,' in payload else payload
        return None if PAYLOAD_HEADER.unpack_from(payload)[0] == 2 else payload

    gap = tmp_path / "gap.mcap"
    _rewrite(src, gap, metadata=foreign, message=drop_episode_2)
    with pytest.warns(DemoIntegrityWarning, match=r"gap\.mcap: episode 3 follows episode 1"):
        got = load_demos(gap)
    assert got["episode"].unique().tolist() == [0, 1, 3, 4]

    plain = tmp_path / "plain.mcap"
    _rewrite(src, plain, metadata=foreign, chunk_crcs=False)
    got = load_demos(plain)  # no chunk CRC, but a data-section CRC that matches
    assert torch.equal(got["observation"], torch.cat([e["observation"] for e in episodes]))
    good = plain.read_bytes()
    bad = bytearray(good)
    at = bad.index(struct.pack("<f", 17.0))
    bad[at + 3] ^= 0x40
    plain.write_bytes(bytes(bad))
    with pytest.raises(DemoCorruptError, match="data-section CRC mismatch"):
        load_demos(plain)
    end = next(start for op, start, _ in records(good) if op == _DATA_END)
    plain.write_bytes(good[:end])  # truncated: no data-section CRC at all
    with pytest.warns(DemoTruncatedWarning), pytest.warns(DemoIntegrityWarning, match="cannot be"):
        load_demos(plain)


def _summary_edited(data: bytes, edit) -> bytes:
    """The file with ``edit(summary: bytearray, start)`` applied and the summary CRC redone."""
    footer = len(data) - 8 - 29
    _, _, start, offsets, _ = struct.unpack_from("<BQQQI", data, footer)
    summary = bytearray(data[start:footer])
    edit(summary, start)
    crc = zlib.crc32(data[footer : footer + 25], zlib.crc32(summary))
    return (
        data[:start]
        + bytes(summary)
        + data[footer : footer + 25]
        + struct.pack("<I", crc)
        + data[-8:]
    )


def test_data_end_crc_and_summary_are_verified_by_load(tmp_path):
    data, _ = _v1_file(tmp_path)  # pixels: a Foxglove image copy in chunks load_demos skips
    path = tmp_path / "damaged.mcap"
    image_chunk = next(
        start
        for start, _ in chunk_groups(data)
        if b'"encoding":"rgb8"' in chunk_records(data, start)
    )
    bad = bytearray(data)
    bad[image_chunk + 200] ^= 0x01  # inside a chunk that is never decompressed
    path.write_bytes(bytes(bad))
    with pytest.raises(DemoCorruptError, match=r"damaged\.mcap: data-section CRC mismatch"):
        load_demos(path)

    def recount(summary: bytearray, start: int) -> None:
        for opcode, a, _ in records(b"\0" * 8 + bytes(summary)):
            if opcode == 0x0B:  # Statistics: message_count first
                at = a - 8 + 9
                (n,) = struct.unpack_from("<Q", summary, at)
                summary[at : at + 8] = struct.pack("<Q", n - 1)

    path.write_bytes(_summary_edited(data, recount))
    with pytest.raises(DemoCorruptError, match="the summary counts"):
        load_demos(path)

    def move_index(summary: bytearray, start: int) -> None:
        opcode, a, _ = next(r for r in records(b"\0" * 8 + bytes(summary)) if r[0] == 0x08)
        at = a - 8 + 9 + 16  # ChunkIndex: chunk_start_offset after the two times
        (offset,) = struct.unpack_from("<Q", summary, at)
        summary[at : at + 8] = struct.pack("<Q", offset + 1)

    path.write_bytes(_summary_edited(data, move_index))
    with pytest.raises(
        DemoCorruptError, match=r"chunks \(offset, \(length, compression, sizes\)\) not in"
    ):
        load_demos(path)

    def retopic(summary: bytearray, start: int) -> None:
        opcode, a, _ = next(r for r in records(b"\0" * 8 + bytes(summary)) if r[0] == 0x04)
        summary[a - 8 + 9 + 8 + 1] ^= 0x20  # a letter of the Channel record's topic

    path.write_bytes(_summary_edited(data, retopic))
    with pytest.raises(DemoCorruptError, match="the summary's channel"):
        load_demos(path)
    path.write_bytes(data[:-12] + bytes(4) + data[-8:])  # the summary CRC zeroed
    with pytest.raises(DemoCorruptError, match="summary CRC is 0"):
        list(iter_episodes(path))


def test_v1_and_v2_image_layouts_load_together_bit_exact(tmp_path):
    """v2 CHW frames (stored as HWC RawImage rows) come back in their declared layout; v1 and
    v2 files load together in either order, every value equal."""
    episodes = [_episode(3 + i, i) for i in range(3)]
    for version in (1, 2):
        with DemoWriter(tmp_path / f"v{version}.mcap", format_version=version) as w:
            for td in episodes:
                w.write_episode(td)
    v2 = load_demos(tmp_path / "v2.mcap")
    # kept in the file's HWC order: a [N, C, H, W] tensor in torch's channels_last layout
    assert v2["pixels"].shape == (12, 3, 4, 4)
    assert v2["pixels"].is_contiguous(memory_format=torch.channels_last)
    every = torch.cat([e["pixels"] for e in episodes])
    assert torch.equal(v2["pixels"], every)
    assert all(
        _same_episode(got, want)
        for got, want in zip(iter_episodes(tmp_path / "v2.mcap"), episodes, strict=True)
    )
    for order in (["v1", "v2"], ["v2", "v1"]):
        both = load_demos([tmp_path / f"{name}.mcap" for name in order])
        assert torch.equal(both["pixels"], torch.cat([every, every]))
        assert torch.equal(both["observation"], torch.cat([e["observation"] for e in episodes * 2]))

"""Bad input: each case raises the project's own error naming the file; truncation keeps data."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
import warnings

import pytest
import torch
from mcap.records import Channel, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from tensordict import TensorDict

from infogail_trl.data import (
    DemoCorruptError,
    DemoFormatError,
    DemoSchemaError,
    DemoTruncatedError,
    DemoTruncatedWarning,
    DemoVersionError,
    DemoWriter,
    NotADemoFileError,
    demo_info,
    iter_episodes,
    load_demos,
    read_demo_metadata,
)
from infogail_trl.data import _scan as scan_module
from infogail_trl.data.format import PAYLOAD_HEADER, READABLE_VERSIONS, metadata_checksum


def _episode(length: int, value: int) -> TensorDict:
    g = torch.Generator().manual_seed(value)
    td = TensorDict(
        observation=torch.randn(length, 4, generator=g),
        action=torch.randn(length, 2, generator=g),
        pixels=torch.randint(0, 256, (length, 3, 4, 4), generator=g, dtype=torch.uint8),
        mode=torch.full((length,), value % 2),
        batch_size=[length],
    )
    td.set(("next", "done"), torch.rand(length, 1, generator=g) > 0.5)
    return td


def _write(path, episodes, **kwargs) -> list[int]:
    """Write the episodes; return the file size after each one (each end flushes)."""
    sizes = []
    with DemoWriter(path, **kwargs) as w:
        for td in episodes:
            w.write_episode(td)
            sizes.append(os.path.getsize(path))
    return sizes


def _same(a: TensorDict, b: TensorDict) -> bool:
    return all(torch.equal(a.get(k), v) for k, v in b.items(include_nested=True, leaves_only=True))


def _rewrite(
    src, dst, *, metadata=None, channel=None, message=None, schema=None, topic=None, chunk_crcs=True
) -> None:
    """Copy an MCAP file record by record, letting callbacks change (or drop) records.

    The copy is uncompressed, with valid CRCs (none on chunks with ``chunk_crcs=False``):
    what another program that rewrote the file would make.
    """
    with open(src, "rb") as f:
        records = list(StreamReader(f).records)
    channels: dict[int, Channel] = {}
    with open(dst, "wb") as out:
        w = Writer(
            out,
            chunk_size=1 << 20,
            compression=CompressionType.NONE,
            enable_crcs=chunk_crcs,
            enable_data_crcs=True,
        )
        w.start()
        for r in records:
            if isinstance(r, DataEnd):  # the summary repeats schemas and channels
                break
            if isinstance(r, Metadata):
                entries = metadata(dict(r.metadata)) if metadata else r.metadata
                w.add_metadata(r.name, entries)
            elif isinstance(r, Schema):
                fields = (r.name, r.encoding, r.data)
                w.register_schema(*(schema(*fields) if schema else fields))
            elif isinstance(r, Channel):
                meta = channel(r.topic, dict(r.metadata)) if channel else r.metadata
                channels[r.id] = r
                name = topic(r.topic) if topic else r.topic
                w.register_channel(name, r.message_encoding, r.schema_id, meta)
            elif isinstance(r, Message):
                data = message(channels[r.channel_id].topic, r.data) if message else r.data
                if data is not None:
                    w.add_message(r.channel_id, r.log_time, data, r.publish_time, r.sequence)
        w.finish()


@pytest.fixture
def good(tmp_path):
    path = tmp_path / "good.mcap"
    episodes = [_episode(5, i) for i in range(4)]
    _write(path, episodes, compression="none", chunk_size=512, format_version=1)  # v1 payloads
    return path, episodes


def test_not_an_mcap_file(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("hello, I am not an MCAP file\n")
    with pytest.raises(NotADemoFileError, match=r"notes\.mcap: not an MCAP file"):
        load_demos(text)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(NotADemoFileError, match="empty"):
        list(iter_episodes(empty))
    foreign = tmp_path / "foreign.mcap"  # an MCAP file, but not a demonstration file
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/chatter", "json", 0)
        w.add_message(cid, 0, b"{}", 0)
        w.finish()
    with pytest.raises(NotADemoFileError, match="not an infogail-trl demonstration file"):
        load_demos(foreign)
    with pytest.raises(FileNotFoundError):
        load_demos(tmp_path / "absent.mcap")


def test_truncated_file_keeps_every_complete_episode(tmp_path):
    path = tmp_path / "full.mcap"
    episodes = [_episode(6, i) for i in range(4)]
    sizes = _write(path, episodes, compression="zstd", chunk_size=256)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    for keep, size in ((2, sizes[1] + (sizes[2] - sizes[1]) // 2), (3, sizes[2] + 40)):
        cut.write_bytes(data[:size])
        with pytest.warns(DemoTruncatedWarning, match=r"cut\.mcap: truncated.*lost 1 incomplete"):
            got = list(iter_episodes(cut))
        assert len(got) == keep
        assert all(_same(g, e) for g, e in zip(got, episodes, strict=False))
        with pytest.warns(DemoTruncatedWarning, match=f"read {keep} complete episode"):
            flat = load_demos(cut)
        assert flat.batch_size[0] == 6 * keep
        with pytest.raises(DemoTruncatedError, match="truncated"):
            load_demos(cut, on_truncated="raise")
        info = demo_info(cut)
        assert (info.episodes, info.truncated, info.lost_episodes) == (keep, True, 1)
    cut.write_bytes(data[: sizes[1]])  # the writer died between two episodes: nothing lost
    with pytest.warns(DemoTruncatedWarning, match="no episode in progress was lost"):
        assert len(list(iter_episodes(cut))) == 2
    cut.write_bytes(data[:100])  # not even the metadata survived
    with pytest.raises(DemoTruncatedError, match="before its 'infogail.demo' metadata"):
        load_demos(cut)


def test_crc_mismatch_is_detected(good, tmp_path):
    path, episodes = good
    data = bytearray(path.read_bytes())
    needle = episodes[2]["observation"][3].numpy().tobytes()  # raw in the file: compression none
    at = data.index(needle)
    data[at + 1] ^= 0x40
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(DemoCorruptError, match=r"flipped\.mcap: CRC mismatch in chunk at byte"):
        load_demos(bad)
    with pytest.raises(DemoCorruptError, match="CRC mismatch"):
        demo_info(bad, verify=True)


def test_missing_channel_or_missing_steps(good, tmp_path):
    path, _ = good
    bad = tmp_path / "missing.mcap"
    _rewrite(path, bad, message=lambda topic, d: None if topic == "/infogail/data/action" else d)
    with pytest.raises(DemoCorruptError, match=r"key \('action',\) has 0 steps.*missing channel"):
        load_demos(bad)
    state = {"n": 0}

    def drop_one(topic, d):
        if topic == "/infogail/data/observation":
            state["n"] += 1
            if state["n"] == 8:  # episode 1, step 2
                return None
        return d

    _rewrite(path, bad, message=drop_one)
    with pytest.raises(DemoCorruptError, match="episode 1: step 3 where step 2 was expected"):
        load_demos(bad, keys=["action"])  # even a key that is not loaded is checked


def test_shape_or_dtype_disagreeing_with_the_declaration(good, tmp_path):
    path, _ = good
    bad = tmp_path / "shape.mcap"
    _rewrite(path, bad, message=lambda topic, d: d[:-4] if topic == "/infogail/data/action" else d)
    with pytest.raises(DemoSchemaError, match=r"key \('action',\).*4 bytes of data.*float32 \[2\]"):
        load_demos(bad)

    def retype(topic, meta):
        if topic == "/infogail/data/action":
            meta["dtype"] = "float64"
        return meta

    _rewrite(path, bad, channel=retype)
    with pytest.raises(DemoSchemaError, match="metadata declares float64.*schema declares float32"):
        load_demos(bad)

    def unknown(topic, meta):
        if topic == "/infogail/data/action":
            meta["dtype"] = "float128"
        return meta

    _rewrite(path, bad, channel=unknown)
    with pytest.raises(DemoSchemaError, match="unknown dtype 'float128'"):
        load_demos(bad)


def test_unknown_or_missing_format_version(good, tmp_path):
    path, _ = good
    bad = tmp_path / "future.mcap"

    newest = max(READABLE_VERSIONS)

    def future(entries):
        entries["format_version"] = str(newest + 1)
        entries["crc32"] = metadata_checksum(entries)
        return entries

    _rewrite(path, bad, metadata=future)
    with pytest.raises(
        DemoVersionError, match=rf"future\.mcap: format_version {newest + 1} is newer"
    ):
        load_demos(bad)
    with pytest.raises(DemoVersionError):
        read_demo_metadata(bad)

    def mislabelled(entries):  # a version-1 file claiming version 2: its channels disagree
        entries["format_version"] = "2"
        entries["crc32"] = metadata_checksum(entries)
        return entries

    _rewrite(path, bad, metadata=mislabelled)
    with pytest.raises(DemoVersionError, match="format_version 1 x-infogail-tensor channel in a"):
        load_demos(bad)

    def none(entries):
        del entries["format_version"]
        return entries

    _rewrite(path, bad, metadata=none)
    with pytest.raises(DemoVersionError, match="no format_version"):
        load_demos(bad)

    def tampered(entries):
        entries["seed"] = "7"  # changed without updating the checksum
        return entries

    _rewrite(path, bad, metadata=tampered)
    with pytest.raises(DemoCorruptError, match="metadata checksum mismatch"):
        read_demo_metadata(bad)


def test_misplaced_step_is_never_loaded(good, tmp_path):
    path, _ = good
    bad = tmp_path / "misplaced.mcap"

    def swap(topic, d):
        if topic == "/infogail/data/pixels":
            episode, step = PAYLOAD_HEADER.unpack_from(d, 0)
            if (episode, step) == (2, 1):
                return PAYLOAD_HEADER.pack(episode, 3) + d[16:]
        return d

    _rewrite(path, bad, message=swap)
    with pytest.raises(DemoCorruptError, match="step 3 where step 1 was expected"):
        load_demos(bad)


_CRASH_SCRIPT = textwrap.dedent(
    """
    import sys, time, torch
    from tensordict import TensorDict
    from infogail_trl.data import DemoWriter

    def episode(n, value):
        return TensorDict(
            observation=torch.full((n, 10), float(value)),
            pixels=torch.full((n, 3, 8, 8), value, dtype=torch.uint8),
            batch_size=[n],
        )

    w = DemoWriter(sys.argv[1], chunk_size=2048)
    for e in range(3):
        w.write_episode(episode(40, e))
    for t in range(60):  # episode 3 in progress: several of its chunks reach the file
        w.add_step(episode(1, 3)[0])
    print("READY", flush=True)
    time.sleep(120)
    """
)


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_writer_process_killed_mid_episode(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _CRASH_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "READY"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    with pytest.warns(DemoTruncatedWarning, match="read 3 complete episode.*lost 1 incomplete"):
        episodes = list(iter_episodes(path))
    assert [int(e["observation"][0, 0]) for e in episodes] == [0, 1, 2]
    for value, ep in enumerate(episodes):
        assert ep.batch_size[0] == 40
        assert (ep["observation"] == value).all() and (ep["pixels"] == value).all()
    info = demo_info(path)
    assert (info.episodes, info.steps, info.lost_episodes) == (3, 120, 1)


class _Timeout(Exception):
    pass


def _alarm(signum, frame):
    raise _Timeout


@pytest.mark.skipif(not hasattr(signal, "SIGALRM"), reason="needs SIGALRM for the time bound")
@pytest.mark.parametrize("threads", [False, True], ids=["inline", "worker-threads"])
def test_fuzz_truncations_and_byte_flips(tmp_path, monkeypatch, threads):
    if threads:  # decode every chunk in worker threads (normally: big ones, with 4+ CPUs)
        monkeypatch.setattr(scan_module, "_PREFETCH_MIN", 0)
        monkeypatch.setattr(scan_module, "_WORKERS", 2)
    rng = random.Random(1234 + threads)
    bases = []
    for compression in ("zstd", "lz4", "none"):
        path = tmp_path / f"base-{compression}.mcap"
        episodes = [_episode(rng.randint(2, 5), i) for i in range(4)]
        _write(path, episodes, compression=compression, chunk_size=300)
        bases.append((path.read_bytes(), episodes))
    case_path = tmp_path / "case.mcap"
    outcomes = {"error": 0, "partial": 0, "full": 0}
    old = signal.signal(signal.SIGALRM, _alarm)
    try:
        for case in range(300):
            data, episodes = bases[case % 3]
            buf = bytearray(data)
            op = rng.choice(["cut", "flip", "both"])
            if op in ("flip", "both"):
                for _ in range(rng.randint(1, 3)):
                    buf[rng.randrange(len(buf))] ^= rng.randint(1, 255)
            if op in ("cut", "both"):
                buf = buf[: rng.randrange(len(buf))]
            case_path.write_bytes(bytes(buf))
            api = rng.choice(["iter", "load", "info", "verify"])
            where = f"case {case} ({op}, {api})"
            signal.setitimer(signal.ITIMER_REAL, 10.0)
            start = time.perf_counter()
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DemoTruncatedWarning)
                    if api == "iter":
                        got = list(iter_episodes(case_path))
                    elif api == "load":
                        flat = load_demos(case_path)
                        got = [flat[flat["episode"] == e] for e in flat["episode"].unique()]
                    else:
                        info = demo_info(case_path, verify=api == "verify")
                        assert info.episodes <= len(episodes), where
                        assert info.steps == sum(e.batch_size[0] for e in episodes[: info.episodes])
                        got = []
            except DemoFormatError as err:
                assert str(case_path) in str(err), where
                outcomes["error"] += 1
                continue
            except _Timeout:
                pytest.fail(f"{where}: no answer within 10 s")
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            assert time.perf_counter() - start < 10, where
            for ep in got:
                index = int(ep["episode"][0])
                assert ep["step"].tolist() == list(range(ep.batch_size[0])), where
                assert _same(ep, episodes[index]), f"{where}: episode {index} differs"
            outcomes["full" if len(got) == len(episodes) else "partial"] += 1
    finally:
        signal.signal(signal.SIGALRM, old)
    assert outcomes["error"] > 50 and outcomes["partial"] + outcomes["full"] > 50, outcomes

"""DemoWriter -> reader round trips: bit-exact dtypes, nested keys, filters, MCAP compatibility."""

from __future__ import annotations

import base64
import json
import threading
import warnings

import numpy as np
import pytest
import torch
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from tensordict import TensorDict

from infogail_trl.data import (
    FORMAT_VERSION,
    DemoSchemaError,
    DemoWriter,
    _scan,
    count_demo_steps,
    demo_info,
    demo_replay_buffer,
    iter_episodes,
    load_demos,
    read_demo_metadata,
)
from infogail_trl.data.format import DTYPES

ALL_DTYPES = [torch_dtype for torch_dtype, _ in DTYPES.values()]


def _random(dtype: torch.dtype, shape: tuple[int, ...], g: torch.Generator) -> torch.Tensor:
    if dtype == torch.bool:
        return torch.rand(shape, generator=g) > 0.5
    if dtype.is_complex:
        return torch.randn(shape, generator=g, dtype=dtype)
    if dtype.is_floating_point:
        x = torch.randn(shape, generator=g, dtype=torch.float64) * 1e3
        x.view(-1)[:3] = torch.tensor([float("inf"), float("-inf"), -0.0])[: x.numel()]
        x = x.to(dtype)
        if x.numel() > 3:  # a signalling NaN with a payload: its bits must survive too
            bits = {2: 0x7C01, 4: 0x7F800001, 8: 0x7FF0000000000001}[x.element_size()]
            if dtype == torch.bfloat16:
                bits = 0x7F81
            ints = {2: torch.int16, 4: torch.int32, 8: torch.int64}[x.element_size()]
            x.view(-1).view(ints)[3] = bits
        return x
    info = torch.iinfo(dtype)
    lo, hi = max(info.min, -(2**62)), min(info.max, 2**62)
    x = torch.randint(lo, hi, shape, generator=g, dtype=torch.int64)
    return x.to(dtype) if dtype != torch.uint64 else x.abs().to(dtype)


def _episode(length: int, seed: int, mode: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        observation=torch.randn(length, 10, generator=g),
        action=torch.randn(length, 2, generator=g),
        pixels=torch.randint(0, 256, (length, 3, 6, 8), generator=g, dtype=torch.uint8),
        mode=torch.full((length,), mode),
        batch_size=[length],
    )
    td.set(("next", "observation"), torch.randn(length, 10, generator=g))
    td.set(("next", "reward"), torch.randn(length, 1, generator=g))
    td.set(("next", "done"), torch.zeros(length, 1, dtype=torch.bool))
    td.set(("next", "deep", "latent"), torch.randn(length, 2, generator=g, dtype=torch.float64))
    return td


def _assert_same(loaded: TensorDict, original: TensorDict) -> None:
    for key, value in original.items(include_nested=True, leaves_only=True):
        got = loaded.get(key)
        assert got.dtype == value.dtype and got.shape == value.shape, key
        got_bytes = got.reshape(-1).view(torch.uint8)
        assert torch.equal(got_bytes, value.reshape(-1).view(torch.uint8)), key


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_dtype_round_trips_bit_exact(tmp_path, compression, version):
    g = torch.Generator().manual_seed(0)
    episodes = []
    for length in (3, 1, 5):
        td = TensorDict(batch_size=[length])
        for i, dtype in enumerate(ALL_DTYPES):
            td.set(("by_dtype", str(dtype).split(".")[-1]), _random(dtype, (length, 2, 3), g))
            td.set(f"scalar_{i}", _random(dtype, (length,), g))
        td.set("empty", torch.zeros(length, 0))
        episodes.append(td)
    path = tmp_path / "dtypes.mcap"
    with DemoWriter(path, compression=compression, chunk_size=256, format_version=version) as w:
        for td in episodes:
            w.write_episode(td)
    loaded = list(iter_episodes(path))
    assert len(loaded) == 3
    for got, want in zip(loaded, episodes, strict=True):
        _assert_same(got, want)
    flat = load_demos(path)
    _assert_same(flat, torch.cat(episodes))
    assert flat["episode"].tolist() == [0] * 3 + [1] + [2] * 5
    assert flat["step"].tolist() == [0, 1, 2, 0, 0, 1, 2, 3, 4]


def test_write_episode_and_add_step_give_the_same_data(tmp_path):
    a, b = _episode(7, seed=1), _episode(4, seed=2, mode=1)
    path = tmp_path / "steps.mcap"
    with DemoWriter(path, metadata={"mode_names": ["x", "y"]}) as w:
        assert w.write_episode(a.unsqueeze(0)) == 0  # [1, T] is accepted
        for step in b.unbind(0):
            w.add_step(step)
        assert w.end_episode() == 1
        assert w.episodes_written == 2 and w.steps_written == 11
    got = list(iter_episodes(path))
    _assert_same(got[0], a)
    _assert_same(got[1], b)
    assert [m for (m, _name) in demo_info(path).modes] == [0, 1]


@pytest.mark.parametrize("version", [1, 2])
def test_file_passes_the_mcap_library_reader_with_crc_validation(tmp_path, version):
    path = tmp_path / "valid.mcap"
    with DemoWriter(path, compression="zstd", chunk_size=512, format_version=version) as w:
        for i in range(3):
            w.write_episode(_episode(6, seed=i))
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        messages = list(reader.iter_messages())
        summary = reader.get_summary()
        metadata = list(reader.iter_metadata())
    assert summary is not None and summary.statistics.message_count == len(messages)
    topics = {channel.topic for _, channel, _ in messages}
    assert "/infogail/episode" in topics and "/infogail/data/next/deep/latent" in topics
    assert ("/infogail/image/pixels" in topics) == (version == 1)  # v2: frames stored once
    assert [m.name for m in metadata] == ["infogail.demo"]
    assert json.loads(metadata[0].metadata["format_version"]) == version
    data_channels = {c.id: c for _, c, _ in messages if c.topic.startswith("/infogail/data/")}
    assert {c.metadata["format_version"] for c in data_channels.values()} == {str(version)}
    with open(path, "rb") as f:  # every chunk carries its CRC (a zero CRC would be damage)
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == len(summary.chunk_indexes) > 3
    assert all(chunk.uncompressed_crc != 0 for chunk in chunks)
    with open(path, "rb") as f:  # the non-seeking reader also checks the data-section CRC
        assert len(list(NonSeekingReader(f, validate_crcs=True).iter_messages())) == len(messages)
    # a step's log time is its global step index times step_duration_ns (default 0.1 s)
    pixels = [m for _, c, m in messages if c.topic == "/infogail/data/pixels"]
    assert [m.log_time for m in pixels] == [i * 100_000_000 for i in range(18)]


def test_version1_foxglove_json_images_hold_the_frames(tmp_path):
    # version 2 stores frames as protobuf foxglove.RawImage: tests/data/test_demo_v2.py
    td = _episode(3, seed=5)
    hwc = TensorDict(cam=td["pixels"].permute(0, 2, 3, 1).contiguous(), batch_size=[3])
    path = tmp_path / "img.mcap"
    with DemoWriter(path, format_version=1) as w:
        w.write_episode(td)
    with DemoWriter(tmp_path / "hwc.mcap", image_keys={"cam": "HWC"}, format_version=1) as w:
        w.write_episode(hwc)
    for file, topic in (
        (path, "/infogail/image/pixels"),
        (tmp_path / "hwc.mcap", "/infogail/image/cam"),
    ):
        with open(file, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            images = [
                (schema, json.loads(m.data))
                for schema, c, m in reader.iter_messages(topics=[topic])
            ]
        assert len(images) == 3
        for t, (schema, msg) in enumerate(images):
            assert schema.name == "foxglove.RawImage" and schema.encoding == "jsonschema"
            assert (msg["width"], msg["height"], msg["encoding"], msg["step"]) == (8, 6, "rgb8", 24)
            frame = np.frombuffer(base64.b64decode(msg["data"]), np.uint8).reshape(6, 8, 3)
            assert np.array_equal(frame, hwc["cam"][t].numpy())
            assert msg["timestamp"] == {"sec": 0, "nsec": t * 100_000_000}
    assert demo_info(path).image_keys == {("pixels",): "/infogail/image/pixels"}
    with DemoWriter(tmp_path / "none.mcap", image_keys=(), format_version=1) as w:
        w.write_episode(td)
    assert demo_info(tmp_path / "none.mcap").image_keys == {}


def _three_mode_file(path, n_per_mode=2, length=4):
    with DemoWriter(path, metadata={"mode_names": ["a", "b", "c"], "env_id": "test"}) as w:
        for i in range(n_per_mode * 3):
            w.write_episode(_episode(length, seed=i, mode=i % 3))
    return path


def test_filters_by_mode_episode_and_key(tmp_path):
    path = _three_mode_file(tmp_path / "modes.mcap")
    by_int = load_demos(path, modes=[1])
    by_name = load_demos(path, modes=["b"])
    assert by_int["episode"].unique().tolist() == [1, 4]
    assert torch.equal(by_int["observation"], by_name["observation"])
    assert (by_int["mode"] == 1).all()
    some = load_demos(path, episodes=[0, 5], keys=["observation", "next"])
    assert some["episode"].unique().tolist() == [0, 5]
    assert set(some.keys(include_nested=True, leaves_only=True)) == {
        "observation",
        "episode",
        "step",
        ("next", "observation"),
        ("next", "reward"),
        ("next", "done"),
        ("next", "deep", "latent"),
    }
    nested = load_demos(path, keys=[("next", "deep", "latent")], modes=[0], episodes=[3])
    assert nested.batch_size == torch.Size([4]) and nested["episode"].tolist() == [3] * 4
    empty = load_demos(path, modes=[2], episodes=[0])
    assert empty.batch_size == torch.Size([0]) and empty["observation"].shape == (0, 10)
    assert count_demo_steps(path, modes=["a", "c"]) == 16
    with pytest.raises(DemoSchemaError, match="not stored"):
        load_demos(path, keys=["velocity"])
    with pytest.raises(ValueError, match="mode_names"):
        load_demos(path, modes=["nope"])


def test_several_files_and_globs_number_episodes_uniquely(tmp_path):
    _three_mode_file(tmp_path / "a.mcap", n_per_mode=1)
    _three_mode_file(tmp_path / "b.mcap", n_per_mode=1)
    both = load_demos(str(tmp_path / "*.mcap"))
    assert both["episode"].unique().tolist() == [0, 1, 2, 3, 4, 5]
    assert load_demos(tmp_path, episodes=[4])["mode"].unique().tolist() == [1]
    with DemoWriter(tmp_path / "other.mcap") as w:
        w.write_episode(TensorDict(observation=torch.zeros(2, 3), batch_size=[2]))
    with pytest.raises(DemoSchemaError, match="different keys"):
        load_demos([tmp_path / "a.mcap", tmp_path / "other.mcap"])
    with pytest.raises(FileNotFoundError):
        load_demos(str(tmp_path / "missing*.mcap"))


def test_writer_rejects_inconsistent_episodes_without_writing(tmp_path):
    path = tmp_path / "strict.mcap"
    with DemoWriter(path, metadata={"mode_names": ["a"]}) as w:
        w.write_episode(_episode(3, seed=0))
        bad = _episode(3, seed=1)
        bad["action"] = bad["action"].double()
        with pytest.raises(ValueError, match="action.*float32"):
            w.write_episode(bad)
        with pytest.raises(ValueError, match="missing"):
            w.write_episode(_episode(3, seed=1).exclude("action"))
        with pytest.raises(ValueError, match="mode 1 has no name"):
            w.write_episode(_episode(3, seed=1, mode=1))
        with pytest.raises(ValueError, match="reserved"):
            w.write_episode(_episode(3, seed=1).set("step", torch.zeros(3)))
        w.add_step(_episode(1, seed=2)[0])
        with pytest.raises(RuntimeError, match="in progress"):
            w.write_episode(_episode(3, seed=1))
        w.discard_episode()
        w.write_episode(_episode(2, seed=3))
    assert [ep.batch_size[0] for ep in iter_episodes(path)] == [3, 2]
    info = demo_info(path, verify=True)
    assert (info.episodes, info.aborted) == (2, 1)
    assert [e["episode"][0].item() for e in iter_episodes(path)] == [0, 2]
    with pytest.raises(FileExistsError):
        DemoWriter(path)
    with pytest.raises(ValueError, match="compression"):
        DemoWriter(tmp_path / "x.mcap", compression="gzip")
    with pytest.raises(ValueError, match="set by the writer"):
        DemoWriter(tmp_path / "y.mcap", metadata={"format_version": 2})


def test_unfinished_episode_is_discarded_on_close_and_on_error(tmp_path):
    path = tmp_path / "close.mcap"
    w = DemoWriter(path)
    w.write_episode(_episode(2, seed=0))
    w.add_step(_episode(1, seed=1)[0])
    with pytest.warns(UserWarning, match="never ended"):
        w.close()
    with pytest.raises(RuntimeError, match="boom"), DemoWriter(tmp_path / "err.mcap") as w2:
        w2.write_episode(_episode(2, seed=0))
        w2.add_step(_episode(1, seed=1)[0])
        raise RuntimeError("boom")
    for p in (path, tmp_path / "err.mcap"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a finished file: no truncation warning
            assert [ep.batch_size[0] for ep in iter_episodes(p)] == [2]
        assert demo_info(p).aborted == 1


def test_metadata_round_trip(tmp_path):
    meta = {
        "env_id": "circles",
        "env_config": {"horizon": 8, "speed": 0.02},
        "seed": 7,
        "expert": {"name": "CirclesExpert"},
        "mode_names": ["a", "b"],
        "notes": "free text ✓",
    }
    path = tmp_path / "meta.mcap"
    with DemoWriter(path, metadata=meta) as w:
        w.write_episode(_episode(2, seed=0))
    got = read_demo_metadata(path)
    assert {k: got[k] for k in meta} == meta
    assert got["format_version"] == FORMAT_VERSION and got["project"] == "infogail-trl"
    with pytest.raises(ValueError, match="mode_names"):
        DemoWriter(tmp_path / "bad.mcap", metadata={"mode_names": "ab"})


@pytest.mark.parametrize("storage", ["memory", "memmap"])
def test_replay_buffer_holds_exactly_the_selected_steps(tmp_path, storage):
    path = _three_mode_file(tmp_path / "rb.mcap", n_per_mode=2, length=5)
    rb = demo_replay_buffer(
        path,
        batch_size=8,
        modes=[0, 2],
        storage=storage,
        scratch_dir=tmp_path / "scratch" if storage == "memmap" else None,
        keys=["observation", "action"],
    )
    assert len(rb) == 20
    everything = rb[:]
    expected = load_demos(path, modes=[0, 2])
    order = torch.argsort(everything["episode"] * 100 + everything["step"])
    assert torch.equal(everything["observation"][order], expected["observation"])
    batch = rb.sample()
    assert batch["observation"].shape == (8, 10) and batch["action"].shape == (8, 2)
    assert set(batch["episode"].tolist()) <= {0, 2, 3, 5}
    with pytest.raises(ValueError, match="no step matches"):
        demo_replay_buffer(path, batch_size=2, modes=[1], episodes=[0])


def test_auto_compression_picks_lz4_for_frames_and_zstd_otherwise(tmp_path):
    frames = TensorDict(
        pixels=torch.zeros(2, 3, 32, 48, dtype=torch.uint8), aux=torch.zeros(2, 3), batch_size=[2]
    )
    vectors = _episode(2, seed=0)  # 3x6x8 pixels: 144 bytes per step, not camera-sized
    for name, td, expected in (("frames", frames, "lz4"), ("vectors", vectors, "zstd")):
        path = tmp_path / f"{name}.mcap"
        with DemoWriter(path) as w:
            assert w.compression == "auto"
            w.write_episode(td)
            assert w.compression == expected
        assert demo_info(path).compressions == [expected]
        assert torch.equal(load_demos(path)["pixels"], td["pixels"])
    with DemoWriter(tmp_path / "empty.mcap") as w:
        pass
    info = demo_info(tmp_path / "empty.mcap", verify=True)
    assert (info.episodes, info.truncated, info.keys) == (0, False, {})


def test_begin_episode_labels_and_discard_before_any_step(tmp_path):
    path = tmp_path / "begin.mcap"
    with DemoWriter(path, metadata={"mode_names": ["a", "b", "c"]}) as w:
        assert w.begin_episode(mode=2) == 0
        w.discard_episode()  # nothing was written for it
        assert w.begin_episode(mode=1) == 1
        with pytest.raises(ValueError, match="no steps"):
            w.end_episode()
        for step in _episode(3, seed=0).exclude("mode").unbind(0):
            w.add_step(step)
        assert w.end_episode() == 1
        with pytest.raises(ValueError, match="mode 7 has no name"):
            w.begin_episode(mode=7)
    (episode,) = list(iter_episodes(path))
    assert episode["episode"].tolist() == [1, 1, 1]
    assert demo_info(path).modes == {(1, "b"): 1}


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_big_chunks_can_be_decoded_by_worker_threads(tmp_path, monkeypatch, compression):
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        pixels=torch.randint(0, 4, (40, 3, 110, 200), generator=g, dtype=torch.uint8),
        action=torch.randn(40, 3, generator=g),
        batch_size=[40],
    )
    path = tmp_path / "big.mcap"
    with DemoWriter(path, compression=compression) as w:
        w.write_episode(td)
        w.write_episode(td[:5])
    threads = []
    decode = _scan.RecordScanner._decode

    def spy(self, job):
        threads.append(threading.current_thread().name)
        return decode(self, job)

    monkeypatch.setattr(_scan.RecordScanner, "_decode", spy)
    monkeypatch.setattr(_scan, "_WORKERS", 2)  # the default with 4+ CPUs
    loaded = load_demos(path)
    assert torch.equal(loaded["pixels"], torch.cat([td["pixels"], td["pixels"][:5]]))
    assert any(name.startswith("mcap-read") for name in threads)
    assert any(not name.startswith("mcap-read") for name in threads)  # small chunks inline


def test_same_data_gives_the_same_file(tmp_path):
    for name in ("a", "b"):
        with DemoWriter(tmp_path / f"{name}.mcap", metadata={"seed": 1}) as w:
            w.write_episode(_episode(4, seed=0))
            w.write_episode(_episode(3, seed=1))
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()

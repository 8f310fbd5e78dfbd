"""Format version 2: every channel decodes with generic MCAP tooling, bit for bit."""

from __future__ import annotations

import json
import os
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from tensordict import TensorDict

from infogail_trl.cli import record as record_cli
from infogail_trl.data import DemoWriter, codecs
from infogail_trl.data import format as fmt
from infogail_trl.experts import collect_circles_demos


def generic_decode(path) -> tuple[dict, dict, list]:
    """Decode every message with mcap + mcap-protobuf-support (+ json) only, in file order.

    Returns ``topic -> list of decoded protobuf messages``, ``topic -> channel`` and the JSON
    episode records.
    """
    decoded: dict[str, list] = {}
    channels: dict[str, object] = {}
    events: list[dict] = []
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            channels[channel.topic] = channel
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                events.append(json.loads(message.data))
                continue
            assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
            decoder = DecoderFactory().decoder_for(channel.message_encoding, schema)
            decoded.setdefault(channel.topic, []).append((message, decoder(message.data)))
    return decoded, channels, events


def values_of(msg, dtype: str) -> np.ndarray:
    """The numbers of a generically decoded ``infogail.Tensor`` as the writer's numpy dtype."""
    values = list(getattr(msg, codecs.value_field(dtype)))
    if dtype == "uint8":
        return np.frombuffer(msg.u8, np.uint8).reshape(tuple(msg.shape))
    if dtype in ("complex64", "complex128"):
        pairs = np.array(values, np.float64).reshape(-1, 2)
        return (pairs[:, 0] + 1j * pairs[:, 1]).astype(dtype).reshape(tuple(msg.shape))
    if dtype == "bfloat16":
        bits = np.array(values, np.float32).view(np.uint32) >> 16
        return bits.astype(np.uint16).reshape(tuple(msg.shape))
    return np.array(values, dtype=fmt.DTYPES[dtype][1]).reshape(tuple(msg.shape))


def same_numbers(got: np.ndarray, expected: np.ndarray, dtype: str) -> bool:
    """Equal bit for bit, except that a NaN only needs to be a NaN: generic decoders go through
    Python floats, which quiet signalling NaNs (our codec keeps their bits: tested below)."""
    if dtype == "bfloat16":
        got, expected = ((a.astype(np.uint32) << 16).view(np.float32) for a in (got, expected))
    if got.dtype.kind in "fc":
        nan = np.isnan(expected)
        if not np.array_equal(np.isnan(got), nan):
            return False
        got, expected = np.where(nan, 0, got), np.where(nan, 0, expected)
    return got.dtype == expected.dtype and got.tobytes() == expected.tobytes()


def check_tensor_channels(decoded, channels, reference: TensorDict, lengths: list[int]) -> None:
    """Every tensor channel of the file equals ``reference`` ([N] steps), step by step."""
    keys = {fmt.normalize_key(k) for k in reference.keys(include_nested=True, leaves_only=True)}
    topics = {fmt.key_to_topic(k) for k in keys}
    assert topics <= set(decoded), sorted(topics - set(decoded))
    episodes = [e for e, n in enumerate(lengths) for _ in range(n)]
    steps = [t for n in lengths for t in range(n)]
    for key in keys:
        topic = fmt.key_to_topic(key)
        channel = channels[topic]
        if "layout" in channel.metadata:
            continue
        dtype = channel.metadata["dtype"]
        assert json.loads(channel.metadata["key"]) == list(key)
        expected = codecs.tensor_to_numpy(reference[key])
        got = decoded[topic]
        assert len(got) == len(expected), topic
        for i, (message, msg) in enumerate(got):
            assert (msg.episode, msg.step, message.sequence) == (episodes[i], steps[i], steps[i])
            assert msg.dtype == dtype and list(msg.shape) == list(expected.shape[1:])
            value = values_of(msg, dtype)
            assert same_numbers(value, expected[i], dtype), (topic, i, value, expected[i])


def test_recorded_circles_file_decodes_channel_by_channel(tmp_path, capsys):
    out = tmp_path / "circles.mcap"
    argv = ["--episodes-per-mode", "2", "--horizon", "6", "--seed", "1", "--out", str(out)]
    assert record_cli.main(argv) == 0
    capsys.readouterr()
    decoded, channels, events = generic_decode(out)
    assert all(ch.metadata["format_version"] == "2" for ch in channels.values())
    expected = collect_circles_demos(episodes_per_mode=2, horizon=6, seed=1).reshape(-1)
    check_tensor_channels(decoded, channels, expected, [6] * 6)
    assert set(decoded) == {
        fmt.key_to_topic(fmt.normalize_key(k))
        for k in expected.keys(include_nested=True, leaves_only=True)
    }
    assert [e["event"] for e in events] == ["start", "end"] * 6
    # the low-dimensional signals are plain numbers in the message, e.g. action[0] of step 0
    message, msg = decoded["/infogail/data/action"][0]
    assert msg.f32[0] == pytest.approx(float(expected["action"][0, 0]))


def test_every_dtype_decodes_generically_and_bit_exact(tmp_path):
    n = 4
    g = torch.Generator().manual_seed(0)
    special = torch.tensor([float("nan"), -0.0, float("inf"), 1e-40, -3.5], dtype=torch.float32)
    data = {
        "f32": torch.cat([special[:n], special[:n]]).reshape(n, 2),
        "f64": torch.randn(n, 3, generator=g, dtype=torch.float64),
        "f16": torch.tensor([6.1e-5, -0.0, 65504.0, float("nan")], dtype=torch.float16),
        "bf16": torch.randn(n, 2, generator=g).to(torch.bfloat16),
        "c64": torch.randn(n, 2, generator=g, dtype=torch.complex64),
        "c128": torch.randn(n, 1, generator=g, dtype=torch.complex128),
        "i8": torch.tensor([-128, 127, 0, -1], dtype=torch.int8),
        "i16": torch.randint(-(2**15), 2**15, (n, 2), generator=g, dtype=torch.int16),
        "i32": torch.randint(-(2**31), 2**31 - 1, (n,), generator=g, dtype=torch.int32),
        "i64": torch.tensor([-(2**63), 2**63 - 1, 0, 7]),
        "u8": torch.randint(0, 256, (n, 5), generator=g, dtype=torch.uint8),
        "u16": torch.tensor([0, 65535, 1, 2], dtype=torch.uint16),
        "u32": torch.tensor([0, 2**32 - 1, 1, 2], dtype=torch.uint32),
        "u64": torch.tensor([0, 2**64 - 1, 1, 2], dtype=torch.uint64),
        "b": torch.tensor([[True, False], [False, False], [True, True], [False, True]]),
    }
    # signalling NaN with a payload in float32 / float16 / bfloat16 bits
    data["f32"].view(torch.int32)[0, 1] = 0x7F800001
    data["f16"].view(torch.int16)[3] = 0x7C01
    data["bf16"].view(torch.int16)[1, 0] = 0x7F81
    episode = TensorDict(data, batch_size=[n])
    path = tmp_path / "dtypes.mcap"
    with DemoWriter(path, format_version=2, compression="zstd") as w:
        w.write_episode(episode)
    decoded, channels, _ = generic_decode(path)
    check_tensor_channels(decoded, channels, episode, [n])
    # our codec: the exact bits, NaN payloads included
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding != "protobuf":
                continue
            codec = codecs.ChannelCodec.from_channel(channel, schema)
            value, ep, step = codec.decode(message.data)
            expected = codecs.tensor_to_numpy(data[codec.key[0]][message.sequence])
            assert value.dtype == expected.dtype and value.shape == expected.shape
            assert value.tobytes() == expected.tobytes(), codec.key
            assert (ep, step) == (0, message.sequence)


def make_frames(n: int, shape: tuple[int, ...], *, seed: int = 0) -> torch.Tensor:
    """Camera-like frames: smooth gradients plus +-3 levels of noise, uint8."""
    rng = np.random.default_rng(seed)
    base = np.linspace(0, 200, int(np.prod(shape)), dtype=np.float64).reshape(shape)
    noise = rng.integers(-3, 4, size=(n, *shape))
    return torch.from_numpy(np.clip(base[None] + noise + 20, 0, 255).astype(np.uint8))


@pytest.mark.parametrize(
    ("shape", "layout"), [((3, 24, 32), "CHW"), ((24, 32, 3), "HWC"), ((24, 32), "HW")]
)
def test_camera_frames_are_foxglove_raw_images_of_the_original_frames(tmp_path, shape, layout):
    n, lengths = 10, [6, 4]
    frames = make_frames(n, shape)
    aux = torch.randn(n, 3)
    path = tmp_path / "cam.mcap"
    with DemoWriter(path, format_version=2, compression="lz4") as w:
        for start, length in zip((0, 6), lengths, strict=True):
            part = slice(start, start + length)
            w.write_episode(TensorDict(pixels=frames[part], aux=aux[part], batch_size=[length]))
    decoded, channels, _ = generic_decode(path)
    assert set(decoded) == {"/infogail/data/pixels", "/infogail/data/aux"}
    check_tensor_channels(decoded, channels, TensorDict(aux=aux, batch_size=[n]), lengths)
    channel = channels["/infogail/data/pixels"]
    assert channel.metadata["layout"] == layout and json.loads(channel.metadata["shape"]) == [
        *shape
    ]
    images = decoded["/infogail/data/pixels"]
    assert len(images) == n
    step_ns = 100_000_000
    for g, (message, img) in enumerate(images):
        assert type(img).DESCRIPTOR.full_name == "foxglove.RawImage"
        channels_n = 1 if layout == "HW" else 3
        height, width = (shape[1], shape[2]) if layout == "CHW" else (shape[0], shape[1])
        assert (img.width, img.height, img.step) == (width, height, width * channels_n)
        assert img.encoding == ("rgb8" if channels_n == 3 else "mono8")
        assert img.frame_id == "pixels"
        assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == g * step_ns
        assert message.log_time == g * step_ns
        hwc = np.frombuffer(img.data, np.uint8).reshape(height, width, channels_n)
        original = frames[g].numpy()
        if layout == "CHW":
            original = original.transpose(1, 2, 0)
        assert np.array_equal(hwc.reshape(original.shape), original), g


def test_camera_file_is_about_the_size_of_the_compressed_raw_frames(tmp_path):
    n, shape = 60, (3, 110, 200)
    frames = make_frames(n, shape)
    action = torch.randn(n, 3)
    path = tmp_path / "cam.mcap"
    with DemoWriter(path, format_version=2, compression="lz4") as w:
        for start in range(0, n, 20):
            part = slice(start, start + 20)
            w.write_episode(TensorDict(pixels=frames[part], action=action[part], batch_size=[20]))
    compressed_raw = len(lz4.frame.compress(frames.numpy().tobytes()))
    ratio = os.path.getsize(path) / compressed_raw
    # the frames are stored once (no JSON/base64 view): within 10% of lz4 of the raw frames
    assert 0.9 < ratio < 1.1, ratio
    v1 = tmp_path / "v1.mcap"
    with DemoWriter(v1, format_version=1, compression="lz4") as w:
        for start in range(0, n, 20):
            part = slice(start, start + 20)
            w.write_episode(TensorDict(pixels=frames[part], action=action[part], batch_size=[20]))
    assert os.path.getsize(v1) > 1.5 * os.path.getsize(path)


def test_codec_rejects_messages_that_disagree_with_the_channel():
    enc = codecs.TensorEncoder("float32", (2,))
    good = enc.message(1, 2, enc.wire_values(np.ones((1, 2), np.float32))[0])
    codec = codecs.ChannelCodec("action", "float32", (2,))
    assert codec.decode(good)[1:] == (1, 2)
    with pytest.raises(codecs.CodecPayloadError, match="shape"):
        codecs.ChannelCodec("action", "float32", (3,)).decode(good)
    with pytest.raises(codecs.CodecPayloadError, match="dtype"):
        codecs.ChannelCodec("action", "int32", (2,)).decode(good)
    with pytest.raises(codecs.CodecPayloadError):
        codec.decode(good[:-1])  # truncated value field
    with pytest.raises(codecs.CodecPayloadError, match="episode"):
        codec.decode(good[2:])  # episode field missing
    with pytest.raises(codecs.CodecPayloadError, match="twice"):
        codec.decode(good[:2] + good)
    bad_bool = codecs.TensorEncoder("bool", (1,)).message(0, 0, b"\x02")
    with pytest.raises(codecs.CodecPayloadError, match="not a bool"):
        codecs.ChannelCodec("done", "bool", (1,)).decode(bad_bool)
    half = codecs.TensorEncoder("bfloat16", (1,))
    not_bf16 = half.message(0, 0, np.float32(1.0 + 2**-20).tobytes())
    with pytest.raises(codecs.CodecPayloadError, match="not a bfloat16"):
        codecs.ChannelCodec("x", "bfloat16", (1,)).decode(not_bf16)


def test_channel_declarations_are_checked(tmp_path):
    path = tmp_path / "d.mcap"
    with DemoWriter(path, format_version=2) as w:
        w.write_episode(TensorDict(action=torch.zeros(2, 2), batch_size=[2]))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    (channel,) = [c for c in summary.channels.values() if c.topic == "/infogail/data/action"]
    schema = summary.schemas[channel.schema_id]
    assert codecs.ChannelCodec.from_channel(channel, schema).key == ("action",)
    channel.metadata["key"] = '["observation"]'  # key edited, topic left alone
    with pytest.raises(codecs.CodecSchemaError, match="belongs on topic"):
        codecs.ChannelCodec.from_channel(channel, schema)
    channel.metadata["key"] = '["action"]'
    channel.metadata["shape"] = "[2, -1]"
    with pytest.raises(codecs.CodecSchemaError, match="shape"):
        codecs.ChannelCodec.from_channel(channel, schema)


def spec_reading_example() -> str:
    """The Python block of section 11 of docs/demo_format.md."""
    text = (Path(__file__).resolve().parents[2] / "docs" / "demo_format.md").read_text()
    section = text[text.index("## 11. Reading a file without infogail-trl") :]
    return section[section.index("```python\n") + 10 : section.index("\n```\n")]


def test_the_spec_reading_example_reads_the_complete_episodes(tmp_path, capsys):
    n = 9
    frames = make_frames(n, (3, 8, 10))
    data = TensorDict(
        pixels=frames,
        action=torch.randn(n, 2),
        mode=torch.zeros(n, dtype=torch.int64),
        done=torch.rand(n, 1) > 0.5,
        batch_size=[n],
    )
    data.set(("next", "reward"), torch.randn(n, 1, dtype=torch.float64))
    path = tmp_path / "demo.mcap"
    with DemoWriter(path, metadata={"mode_names": ["a"]}) as w:
        w.write_episode(data[:4])
        for step in data[4:6].unbind(0):  # an aborted episode: the example must skip it
            w.add_step(step)
        w.discard_episode()
        for step in data[4:].unbind(0):
            w.add_step(step)
        w.end_episode()
    scope: dict = {}
    exec(spec_reading_example().replace('"demo.mcap"', repr(str(path))), scope)
    assert "2 complete episodes" in capsys.readouterr().out
    episodes = scope["episodes"]
    assert [e["episode"] for e in episodes] == [0, 2]
    for e, part in zip(episodes, (data[:4], data[4:]), strict=True):
        for key, value in part.items(include_nested=True, leaves_only=True):
            key = fmt.normalize_key(key)
            assert np.array_equal(e["data"][key], value.numpy()), key


def test_messages_serialized_by_the_protobuf_library_decode_the_same():
    # another program writing to the spec with protobuf's own serializer: field order and
    # omitted empty fields differ from our writer's bytes; the values must not
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(codecs.tensor_schema_data()).file:
        pool.Add(file)
    tensor_cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("infogail.Tensor"))
    cases = [
        ("float32", (), {"f32": [2.5]}),
        ("int64", (3,), {"i64": [-(2**63), 0, 5]}),
        ("bool", (2,), {"bools": [True, False]}),
        ("uint8", (0,), {}),  # no values: the value field is omitted
    ]
    for dtype, shape, values in cases:
        msg = tensor_cls(episode=0, step=4, dtype=dtype, shape=list(shape), **values)
        data = msg.SerializeToString()
        expected = next(iter(values.values()), [])
        encoder = codecs.TensorEncoder(dtype, shape)
        wire = encoder.wire_values(np.array(expected, codecs.numpy_dtype(dtype)).reshape(1, *shape))
        # our writer's bytes are protobuf's own serialization, except that it keeps an empty
        # shape field (scalars) and an empty value field, which protobuf omits
        assert (data == encoder.message(0, 4, wire[0])) == (shape != () and dtype != "uint8")
        value, episode, step = codecs.ChannelCodec("k", dtype, shape).decode(data)
        assert (episode, step) == (0, 4)
        assert value.shape == shape and value.dtype == codecs.numpy_dtype(dtype)
        assert value.tolist() == (expected[0] if shape == () else expected)
    with pytest.raises(codecs.CodecPayloadError, match="f32"):  # values missing: an error
        codecs.ChannelCodec("k", "float32", (2,)).decode(
            tensor_cls(episode=0, step=0, dtype="float32", shape=[2]).SerializeToString()
        )


def test_schema_descriptors_are_checked_by_their_fields():
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet.FromString(codecs.tensor_schema_data())
    for field in fds.file[0].message_type[0].field:  # as protoc might write it: no json names
        field.ClearField("json_name")
    codecs.check_schema(codecs.TENSOR_SCHEMA_NAME, fds.SerializeToString())
    fds.file[0].message_type[0].field[4].type = descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE
    with pytest.raises(codecs.CodecSchemaError, match="f32"):  # f32 declared double
        codecs.check_schema(codecs.TENSOR_SCHEMA_NAME, fds.SerializeToString())
    with pytest.raises(codecs.CodecSchemaError, match="not a FileDescriptorSet"):
        codecs.check_schema(codecs.IMAGE_SCHEMA_NAME, b"\xff\xff")
    codecs.check_schema(codecs.IMAGE_SCHEMA_NAME, codecs.image_schema_data())

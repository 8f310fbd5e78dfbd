"""Benchmark: demonstrations in MCAP against torch.save / numpy.savez of the same data.

Data: ``--steps`` steps (default 10,000) of a 3x110x200 uint8 camera frame, a 10-float ``aux``
vector and a 3-float ``action``, in episodes of ``--episode-length`` (200) steps. Two kinds of
frames (``--frames``, both by default): ``rendered``, a road scene of flat colours, scrolling
lane marks and moving cars like highway-env's frames, and ``noisy``, the same with +-3 levels of
sensor noise on every pixel (camera-like: it compresses about 2:1).

For each format version (``--format-version``: 1, the raw tensor payloads plus a base64 JSON
Foxglove copy of each frame; 2, protobuf tensors and ``foxglove.RawImage`` frames, the only copy)
and MCAP compression it measures writing (``DemoWriter``), reading everything into one
TensorDict (``load_demos``, every check on), streaming episode by episode (``iter_episodes``),
the file size against the raw bytes, and the peak memory of a streaming read (tracemalloc,
separate pass); and the same data through ``numpy.savez`` / ``numpy.load`` and ``torch.save`` /
``torch.load``. Then (``--readers``, on by default) the ``mcap`` package's own readers on the
default-compression files, in the same round-robin: ``make_reader(...).iter_messages()``
seeking (summary, log-time order) and streaming (a non-seekable stream: file order), CRC
validation on and off, and ``iter_decoded_messages`` with ``mcap-protobuf-support`` (version 2:
protobuf decoded to Python objects, no tensors assembled); every library row only touches each
message's bytes, so it is a lower bound on a reader built on it.

Every file is read after it is written (the page cache is warm for all formats alike); reads
are timed round-robin over the formats, ``--repeat`` (5) rounds, best time kept, so that load
from other processes on a shared machine hits every format alike. Ratios are printed against
``numpy.load`` (target: MCAP within 3x)
and against the ~50 steps/s at which highway-env renders frames here (target: 10x faster).

Run: ``.venv/bin/python bench/demos.py [--steps 2000] [--frames rendered] [--compression lz4]``.
"""

from __future__ import annotations

import argparse
import gc
import io
import os
import shutil
import tempfile
import time
import tracemalloc
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict

from infogail_trl.data import DemoWriter, iter_episodes, load_demos

try:  # the format's own library, for the reader comparison
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
except ImportError:  # pragma: no cover - both are dependencies of the package
    make_reader = DecoderFactory = None

H, W = 110, 200
ENV_STEPS_PER_S = 50.0  # highway-fast-v0 on one core of this machine (shared/REFERENCE.md)


def make_frames(n: int, *, noisy: bool, seed: int = 0) -> np.ndarray:
    """``n`` road-scene frames ``[n, 3, H, W]`` uint8: road, scrolling lane marks, four cars."""
    rng = np.random.default_rng(seed)
    frames = np.empty((n, 3, H, W), dtype=np.uint8)
    grass = np.array([60, 140, 60], np.uint8)[:, None, None]
    road = np.array([100, 100, 100], np.uint8)[:, None, None]
    colours = rng.integers(40, 255, size=(4, 3), dtype=np.uint8)
    speed = rng.uniform(0.5, 3.0, size=4)
    xs = np.arange(W)
    for i in range(n):
        f = frames[i]
        f[:] = road
        f[:, :12] = grass
        f[:, -12:] = grass
        dash = ((xs + 4 * i) % 40) < 20
        for y in (30, 55, 80):
            f[:, y : y + 2, dash] = 255
        for k in range(4):
            x = int((37 * k + speed[k] * i) % (W - 24))
            y = 16 + 25 * k
            f[:, y : y + 12, x : x + 24] = colours[k][:, None, None]
    if noisy:
        for start in range(0, n, 500):  # in blocks: the int16 copy of everything is large
            block = frames[start : start + 500].astype(np.int16)
            block += rng.integers(-3, 4, size=block.shape, dtype=np.int16)
            frames[start : start + 500] = np.clip(block, 0, 255).astype(np.uint8)
    return frames


def best_times(tasks: dict[str, Callable[[], object]], rounds: int) -> dict[str, float]:
    """Best wall time of each task over ``rounds`` round-robin rounds."""
    best = dict.fromkeys(tasks, float("inf"))
    for _ in range(rounds):
        for name, fn in tasks.items():
            gc.collect()
            t0 = time.perf_counter()
            out = fn()
            best[name] = min(best[name], time.perf_counter() - t0)
            del out
    return best


def once(fn: Callable[[], object]) -> float:
    gc.collect()
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def peak_memory(fn: Callable[[], object]) -> int:
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


class _Stream(io.RawIOBase):
    """A file seen as a non-seekable stream (what ``make_reader`` streams from)."""

    def __init__(self, path: str) -> None:
        self._f = open(path, "rb")  # noqa: SIM115

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        return self._f.readinto(b)

    def close(self) -> None:
        self._f.close()
        super().close()


def library_reads(path: str, version: int) -> dict[str, Callable[[], object]]:
    """The mcap package's readers over every message of ``path`` (bytes touched, no tensors)."""
    if make_reader is None:
        return {}

    def messages(*, seeking: bool, crcs: bool) -> int:
        with open(path, "rb") if seeking else _Stream(path) as f:
            reader = make_reader(f, validate_crcs=crcs)
            return sum(len(m.data) for _, _, m in reader.iter_messages(log_time_order=seeking))

    out: dict[str, Callable[[], object]] = {
        "mcap seeking, CRCs": lambda: messages(seeking=True, crcs=True),
        "mcap seeking, no CRCs": lambda: messages(seeking=True, crcs=False),
        "mcap streaming, CRCs": lambda: messages(seeking=False, crcs=True),
        "mcap streaming, no CRCs": lambda: messages(seeking=False, crcs=False),
    }
    if version >= 2 and DecoderFactory is not None:

        def decoded() -> int:
            with open(path, "rb") as f:
                reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
                channels = reader.get_summary().channels.values()
                topics = [c.topic for c in channels if c.message_encoding == "protobuf"]
                return sum(1 for _ in reader.iter_decoded_messages(topics=topics))

        out["mcap iter_decoded_messages"] = decoded
    return out


def run(kind: str, args: argparse.Namespace, scratch: str) -> None:
    n, length = args.steps, args.episode_length
    rng = np.random.default_rng(1)
    arrays = {
        "pixels": make_frames(n, noisy=kind == "noisy"),
        "aux": rng.standard_normal((n, 10), dtype=np.float32),
        "action": rng.uniform(-1, 1, size=(n, 3)).astype(np.float32),
    }
    tensors = {k: torch.from_numpy(v) for k, v in arrays.items()}
    raw_bytes = sum(v.nbytes for v in arrays.values())
    mb = raw_bytes / 1e6
    print(
        f"\n== {kind} frames: {n} steps (3x{H}x{W} uint8 + aux 10 f32 + action 3 f32), "
        f"episodes of {length}, raw {mb:.1f} MB"
    )
    npz, pt = os.path.join(scratch, "demo.npz"), os.path.join(scratch, "demo.pt")
    write_s = {
        "numpy.savez/load": once(lambda: np.savez(npz, **arrays)),
        "torch.save/load": once(lambda: torch.save(tensors, pt)),
    }
    sizes = {"numpy.savez/load": os.path.getsize(npz), "torch.save/load": os.path.getsize(pt)}
    reads: dict[str, Callable[[], object]] = {
        "numpy.savez/load": lambda: dict(np.load(npz).items()),
        "torch.save/load": lambda: torch.load(pt),
    }
    streams: dict[str, Callable[[], object]] = {}
    peaks: dict[str, int] = {}
    library: dict[str, Callable[[], object]] = {}
    for version, compression in [(v, c) for v in args.format_version for c in args.compression]:
        name = f"MCAP v{version} {compression}"
        path = os.path.join(scratch, f"demo-v{version}-{compression}.mcap")

        def write(path=path, compression=compression, version=version) -> None:
            with DemoWriter(
                path,
                compression=compression,
                chunk_size=args.chunk_size,
                overwrite=True,
                format_version=version,
            ) as w:
                for start in range(0, n, length):
                    part = {k: v[start : start + length] for k, v in tensors.items()}
                    w.write_episode(TensorDict(part, batch_size=[len(part["aux"])]))

        write_s[name] = once(write)
        sizes[name] = os.path.getsize(path)
        loaded = load_demos(path)
        for key, value in tensors.items():
            assert torch.equal(loaded[key], value), f"{name}: {key} did not round-trip"
        del loaded
        reads[name] = lambda path=path: load_demos(path)
        streams[name] = lambda path=path: sum(ep.batch_size[0] for ep in iter_episodes(path))
        peaks[name] = peak_memory(lambda path=path: [None for _ in iter_episodes(path)])
        if args.readers and compression == "lz4":  # what DemoWriter's "auto" picks for frames
            for reader, fn in library_reads(path, version).items():
                library[f"{reader} (v{version} lz4)"] = fn
                peaks[f"{reader} (v{version} lz4)"] = peak_memory(fn)
    read_s = best_times({**reads, **library}, args.repeat)
    stream_s = best_times(streams, args.repeat)
    t_numpy = read_s["numpy.savez/load"]

    head = (
        f"{'format':<20}{'write st/s':>11}{'write MB/s':>11}{'read st/s':>11}{'read MB/s':>10}"
        f"{'stream st/s':>12}{'size/raw':>10}{'stream peak MB':>15}{'read/numpy':>11}"
    )
    print(head)
    print("-" * len(head))
    for name in reads:
        t_w, t_r = write_s[name], read_s[name]
        stream = f"{n / stream_s[name]:>12.0f}" if name in stream_s else f"{'-':>12}"
        peak = f"{peaks[name] / 1e6:>15.1f}" if name in peaks else f"{'-':>15}"
        print(
            f"{name:<20}{n / t_w:>11.0f}{mb / t_w:>11.0f}{n / t_r:>11.0f}{mb / t_r:>10.0f}"
            f"{stream}{sizes[name] / raw_bytes:>10.3f}{peak}{t_r / t_numpy:>10.2f}x"
        )
    print("(DemoWriter's default compression, 'auto', picks lz4 for this data: frames)")
    if library:
        print(
            f"\n{'reader, every message of the file':<48}{'steps/s':>9}{'MB/s':>7}"
            f"{'peak MB':>9}{'time/numpy':>11}"
        )
        for name in library:
            t_r = read_s[name]
            print(
                f"{name:<48}{n / t_r:>9.0f}{mb / t_r:>7.0f}{peaks[name] / 1e6:>9.1f}"
                f"{t_r / t_numpy:>10.2f}x"
            )
    for name in streams:
        t_r = read_s[name]
        ok = "ok" if n / t_r >= 10 * ENV_STEPS_PER_S and t_r <= 3 * t_numpy else "MISSED"
        print(
            f"{name}: load_demos {n / t_r / ENV_STEPS_PER_S:.0f}x the ~{ENV_STEPS_PER_S:.0f} "
            f"steps/s of highway-env (target >= 10x), {t_r / t_numpy:.2f}x the time of "
            f"numpy.load (target <= 3x): {ok}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--episode-length", type=int, default=200)
    parser.add_argument("--frames", nargs="+", choices=["rendered", "noisy"], default=None)
    parser.add_argument("--compression", nargs="+", default=["zstd", "lz4", "none"])
    parser.add_argument("--format-version", nargs="+", type=int, default=[1, 2])
    parser.add_argument(
        "--readers",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also time the mcap package's readers on the lz4 files",
    )
    parser.add_argument("--chunk-size", type=int, default=1 << 20)
    parser.add_argument("--repeat", type=int, default=5, help="read rounds (best time kept)")
    parser.add_argument("--dir", default=None, help="scratch folder (a temporary one by default)")
    args = parser.parse_args(argv)
    print(
        f"torch {torch.__version__}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    scratch = args.dir or tempfile.mkdtemp(prefix="bench_demos_")
    os.makedirs(scratch, exist_ok=True)
    try:
        for kind in args.frames or ["rendered", "noisy"]:
            run(kind, args, scratch)
    finally:
        if args.dir is None:
            shutil.rmtree(scratch, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

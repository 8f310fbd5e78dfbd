"""Benchmark: demonstrations in MCAP against torch.save / numpy.savez of the same data.

Data: ``--steps`` steps (default 10,000) of a 3x110x200 uint8 camera frame (a rendered road
scene: flat colours, lane marks and moving cars, like highway-env's frames; ``--frames noisy``
adds sensor noise), a 10-float ``aux`` vector and a 3-float ``action``, in episodes of
``--episode-length`` steps. For each MCAP compression it measures writing (``DemoWriter``,
Foxglove image channel included), reading (``load_demos``: everything into one TensorDict;
``iter_episodes``: streaming), the file size against the raw bytes, and the peak memory of the
streaming read (tracemalloc, in a separate pass); then the same for ``torch.save`` /
``torch.load`` and ``numpy.savez`` / ``numpy.load``. Every file is read right after it is written
(page cache warm for all of them alike); read times are the best of ``--repeat`` runs (3), as
the machine may be shared. Ratios are printed against ``numpy.load`` and against
the ~50 steps/s at which highway-env produces frames on this machine.

Run: ``.venv/bin/python bench/demos.py [--steps 2000] [--compression zstd lz4 none]``.
"""

from __future__ import annotations

import argparse
import gc
import os
import shutil
import tempfile
import time
import tracemalloc

import numpy as np
import torch
from tensordict import TensorDict

from infogail_trl.data import DemoWriter, iter_episodes, load_demos

H, W = 110, 200
ENV_STEPS_PER_S = 50.0  # highway-fast-v0 on one core of this machine (shared/REFERENCE.md)


def make_frames(n: int, *, noisy: bool, seed: int = 0) -> np.ndarray:
    """``n`` road-scene frames ``[n, 3, H, W]`` uint8: road, scrolling lane marks, four cars."""
    rng = np.random.default_rng(seed)
    frames = np.empty((n, 3, H, W), dtype=np.uint8)
    grass = np.array([60, 140, 60], np.uint8)[:, None, None]
    road = np.array([100, 100, 100], np.uint8)[:, None, None]
    colours = rng.integers(40, 255, size=(4, 3), dtype=np.uint8)
    lanes = (30, 55, 80)
    speed = rng.uniform(0.5, 3.0, size=4)
    xs = np.arange(W)
    for i in range(n):
        f = frames[i]
        f[:] = road
        f[:, :12] = grass
        f[:, -12:] = grass
        dash = ((xs + 4 * i) % 40) < 20
        for y in lanes:
            f[:, y : y + 2, dash] = 255
        for k in range(4):
            x = int((37 * k + speed[k] * i) % (W - 24))
            y = 16 + 25 * k
            f[:, y : y + 12, x : x + 24] = colours[k][:, None, None]
    if noisy:
        noise = rng.integers(-3, 4, size=frames.shape, dtype=np.int16)
        frames = np.clip(frames.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    return frames


REPEAT = 3


def timed(fn, repeat: int = 1):
    """(result of the last call, best wall time of ``repeat`` calls)."""
    best = float("inf")
    out = None
    for _ in range(repeat):
        out = None
        gc.collect()
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def peak_memory(fn) -> int:
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--episode-length", type=int, default=200)
    parser.add_argument("--compression", nargs="+", default=["zstd", "lz4", "none"])
    parser.add_argument("--chunk-size", type=int, default=1 << 20)
    parser.add_argument("--frames", choices=["rendered", "noisy"], default="rendered")
    parser.add_argument("--dir", default=None, help="scratch folder (a temporary one by default)")
    parser.add_argument("--repeat", type=int, default=REPEAT, help="reads: best of this many")
    args = parser.parse_args(argv)
    rep = args.repeat

    n, length = args.steps, args.episode_length
    frames = make_frames(n, noisy=args.frames == "noisy")
    rng = np.random.default_rng(1)
    arrays = {
        "pixels": frames,
        "aux": rng.standard_normal((n, 10), dtype=np.float32),
        "action": rng.uniform(-1, 1, size=(n, 3)).astype(np.float32),
    }
    tensors = {k: torch.from_numpy(v) for k, v in arrays.items()}
    raw_bytes = sum(v.nbytes for v in arrays.values())
    mb = raw_bytes / 1e6
    print(
        f"data: {n} steps ({args.frames} 3x{H}x{W} uint8 frames + aux 10 f32 + action 3 f32), "
        f"episodes of {length}, raw {mb:.1f} MB; torch {torch.__version__}, numpy {np.__version__}"
    )
    scratch = args.dir or tempfile.mkdtemp(prefix="bench_demos_")
    os.makedirs(scratch, exist_ok=True)
    rows: list[tuple[str, float, float, float, float | None, int]] = []
    try:
        # ---- baselines
        npz = os.path.join(scratch, "demo.npz")
        _, t_w = timed(lambda: np.savez(npz, **arrays))
        _, t_r = timed(lambda: {k: v for k, v in np.load(npz).items()}, rep)
        rows.append(("numpy.savez/load", t_w, t_r, os.path.getsize(npz), None, 0))
        t_numpy = t_r
        pt = os.path.join(scratch, "demo.pt")
        _, t_w = timed(lambda: torch.save(tensors, pt))
        _, t_r = timed(lambda: torch.load(pt), rep)
        rows.append(("torch.save/load", t_w, t_r, os.path.getsize(pt), None, 0))

        # ---- MCAP
        for compression in args.compression:
            path = os.path.join(scratch, f"demo-{compression}.mcap")

            def write(path=path, compression=compression):
                with DemoWriter(
                    path, compression=compression, chunk_size=args.chunk_size, overwrite=True
                ) as w:
                    for start in range(0, n, length):
                        stop = min(start + length, n)
                        w.write_episode(
                            TensorDict(
                                {k: v[start:stop] for k, v in tensors.items()},
                                batch_size=[stop - start],
                            )
                        )

            _, t_w = timed(write)
            loaded, t_r = timed(lambda path=path: load_demos(path), rep)
            assert torch.equal(loaded["pixels"], tensors["pixels"]), "round trip failed"
            assert torch.equal(loaded["aux"], tensors["aux"]), "round trip failed"
            del loaded
            _, t_s = timed(
                lambda path=path: sum(ep.batch_size[0] for ep in iter_episodes(path)), rep
            )
            peak = peak_memory(lambda path=path: [None for _ in iter_episodes(path)])
            rows.append((f"MCAP {compression}", t_w, t_r, os.path.getsize(path), t_s, peak))
    finally:
        if args.dir is None:
            shutil.rmtree(scratch, ignore_errors=True)

    print()
    head = (
        f"{'format':<18}{'write st/s':>11}{'write MB/s':>11}{'read st/s':>11}{'read MB/s':>10}"
        f"{'stream st/s':>12}{'size/raw':>9}{'stream peak MB':>15}{'read vs numpy':>14}"
    )
    print(head)
    print("-" * len(head))
    for name, t_w, t_r, size, t_s, peak in rows:
        stream = f"{n / t_s:>12.0f}" if t_s else f"{'-':>12}"
        peak_s = f"{peak / 1e6:>15.1f}" if peak else f"{'-':>15}"
        print(
            f"{name:<18}{n / t_w:>11.0f}{mb / t_w:>11.0f}{n / t_r:>11.0f}{mb / t_r:>10.0f}"
            f"{stream}{size / raw_bytes:>9.3f}{peak_s}{t_r / t_numpy:>13.2f}x"
        )
    print()
    for name, _, t_r, _, _, _ in rows:
        if name.startswith("MCAP"):
            print(
                f"{name}: reads {n / t_r / ENV_STEPS_PER_S:.0f}x faster than highway-env produces "
                f"frames (~{ENV_STEPS_PER_S:.0f} steps/s; target >= 10x) and takes "
                f"{t_r / t_numpy:.2f}x the time of numpy.load (target <= 3x)"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

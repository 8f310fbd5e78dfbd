"""``infogail-demos``: inspect and verify MCAP demonstration files.

``info FILE...`` prints episodes, steps, keys (dtype, shape), modes (episodes per mode) and the
metadata; ``check FILE...`` reads every byte and reports damage (exit status 1 if any);
``view FILE [--episode N] [--out PNG]`` draws one episode as a PNG contact sheet: frames of its
image keys and traces of its low-dimensional signals (action, aux, observation, ...).

Example:
    >>> import tempfile
    >>> from infogail_trl.cli.demos import main
    >>> from infogail_trl.data import ensure_circles_demos
    >>> path = ensure_circles_demos(tempfile.mkdtemp() + "/c.mcap", episodes_per_mode=1,
    ...                             horizon=8, speed=0.02, seed=0)
    >>> main(["check", str(path)])  # doctest: +ELLIPSIS
    ok ... 3 episodes, 24 steps
    0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from infogail_trl.data import (
    DemoFormatError,
    DemoInfo,
    demo_info,
    iter_episodes,
    read_demo_metadata,
)
from infogail_trl.data import format as fmt
from infogail_trl.data.writer import infer_image_layout

__all__ = ["format_info", "main", "view_episode"]

_FIRST_TRACES = (("action",), ("aux",))
_MAX_TRACE_VALUES = 16  # a float leaf with at most this many values per step is plotted


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def format_info(info: DemoInfo) -> str:
    """The text ``infogail-demos info`` prints for one file."""
    lines = [f"file: {info.path}"]
    status = "complete"
    if info.truncated:
        status = f"TRUNCATED ({info.truncation}): {info.lost_episodes} incomplete episode(s) lost"
    lines.append(f"status: {status}")
    lines.append(
        f"size: {_size(info.file_size)}   format_version: {info.format_version}   "
        f"compression: {', '.join(info.compressions) or '-'}"
    )
    if info.lengths:
        lengths = (
            f" (length min {min(info.lengths)}, mean {sum(info.lengths) / len(info.lengths):.1f},"
            f" max {max(info.lengths)})"
        )
    else:
        lengths = ""
    lines.append(f"episodes: {info.episodes}   steps: {info.steps}{lengths}")
    if info.aborted:
        lines.append(f"aborted episodes (skipped by readers): {info.aborted}")
    lines.append("modes:")
    if not info.modes:
        lines.append("  (none)")
    for (label, name), count in sorted(
        info.modes.items(), key=lambda kv: (kv[0][0] is None, kv[0])
    ):
        tag = "unlabelled" if label is None else f"{label}" + (f" {name}" if name else "")
        lines.append(f"  {tag}: {count} episode(s)")
    lines.append("keys:")
    width = max((len("/".join(k)) for k in info.keys), default=0)
    for key, spec in info.keys.items():
        text = "/".join(key)
        extra = ""
        if key in info.image_keys:  # v2: the data channel itself is the image; v1: a JSON copy
            topic = info.image_keys[key]
            extra = "  (foxglove.RawImage)" if topic == fmt.key_to_topic(key) else f"  ({topic})"
        lines.append(f"  {text:<{width}}  {spec.dtype:<8} {list(spec.shape)}{extra}")
    lines.append("metadata:")
    for key in sorted(info.metadata):
        lines.append(f"  {key}: {json.dumps(info.metadata[key], sort_keys=True)}")
    return "\n".join(lines)


def _as_json(info: DemoInfo) -> dict[str, Any]:
    return {
        "path": info.path,
        "complete": info.complete,
        "truncation": info.truncation,
        "lost_episodes": info.lost_episodes,
        "file_size": info.file_size,
        "format_version": info.format_version,
        "compressions": info.compressions,
        "episodes": info.episodes,
        "steps": info.steps,
        "aborted": info.aborted,
        "modes": [
            {"mode": label, "name": name, "episodes": n}
            for (label, name), n in sorted(info.modes.items(), key=lambda kv: str(kv[0]))
        ],
        "keys": {
            "/".join(k): {"dtype": s.dtype, "shape": list(s.shape)} for k, s in info.keys.items()
        },
        "image_topics": {"/".join(k): t for k, t in info.image_keys.items()},
        "metadata": info.metadata,
    }


def _trace_keys(episode, requested: Sequence[str] | None) -> list[tuple[str, ...]]:
    """The keys plotted as traces: the requested ones, or action, aux and every other
    top-level float leaf with at most 16 values per step."""
    leaves = {
        fmt.normalize_key(k): v
        for k, v in episode.items(include_nested=True, leaves_only=True)
        if k not in fmt.RESERVED_KEYS
    }
    if requested is not None:
        keys = [fmt.normalize_key(tuple(k.split("/"))) for k in requested]
        missing = [k for k in keys if k not in leaves]
        if missing:
            raise KeyError(f"keys {missing} are not in the episode (it has {sorted(leaves)})")
        return keys
    small = [
        k
        for k, v in sorted(leaves.items())
        if len(k) == 1 and v.is_floating_point() and v[0].numel() <= _MAX_TRACE_VALUES
    ]
    return [k for k in _FIRST_TRACES if k in small] + [k for k in small if k not in _FIRST_TRACES]


def _as_hwc(frame: torch.Tensor, layout: str) -> np.ndarray:
    a = frame.numpy()
    if layout == "CHW":
        a = a.transpose(1, 2, 0)
    if layout == "HW" or a.shape[-1] == 1:
        return a.reshape(a.shape[0], a.shape[1])
    return a


def view_episode(
    path: str | os.PathLike[str],
    *,
    episode: int | None = None,
    out: str | os.PathLike[str] | None = None,
    frames: int = 8,
    keys: Sequence[str] | None = None,
) -> Path:
    """Draw one episode as a PNG contact sheet; returns the PNG's path.

    The sheet has one row of ``frames`` evenly spaced frames per image key (uint8 leaves of
    image shape: ``[3|1, H, W]``, ``[H, W, 3|1]``, ``[H, W]``) and one plot per trace key
    (``keys``, ``"next/reward"`` for nested ones; by default ``action``, ``aux`` and every other
    top-level float leaf with at most 16 values per step), against the step index. Rendered with
    matplotlib's Agg canvas: no display needed.

    Args:
        path: the demonstration file.
        episode: the episode id (``iter_episodes``' numbering); the first complete one by default.
        out: the PNG to write; default ``<file>.episode<N>.png`` beside the file.
        frames: how many frames per image key.
        keys: the trace keys (see above).

    Example:
        >>> import tempfile
        >>> from infogail_trl.data import ensure_circles_demos
        >>> path = ensure_circles_demos(tempfile.mkdtemp() + "/c.mcap", episodes_per_mode=1,
        ...                             horizon=8, speed=0.02, seed=0)
        >>> view_episode(path, episode=1).name
        'c.episode1.png'
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not isinstance(frames, int) or frames < 1:
        raise ValueError(f"view_episode: frames must be a positive int, got {frames!r}")
    selected = None if episode is None else [int(episode)]
    data = next(iter(iter_episodes(path, episodes=selected)), None)
    if data is None:
        which = "no complete episode" if episode is None else f"no complete episode {episode}"
        raise ValueError(f"{os.fspath(path)}: {which} to view")
    index = int(data["episode"][0])
    length = data.batch_size[0]
    images = []
    leaves = {fmt.normalize_key(k): v for k, v in data.items(True, True)}
    for key, value in sorted(leaves.items()):
        if value.dtype == torch.uint8:
            layout = infer_image_layout(tuple(value.shape[1:]))
            if layout is not None:
                images.append((key, value, layout))
    traces = _trace_keys(data, keys)
    if not images and not traces:
        raise ValueError(f"{os.fspath(path)}: episode {index} has no image and no float key")
    columns = min(frames, length) if images else 1
    rows = len(images) + len(traces)
    heights = [1.6] * len(images) + [1.4] * len(traces)
    fig = Figure(figsize=(max(8.0, 1.6 * columns), sum(heights) + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(rows, columns, height_ratios=heights)
    mode = data.get("mode", None)
    label = ""
    if mode is not None:
        names = read_demo_metadata(path).get("mode_names") or []
        m = int(mode[0])
        label = f", mode {m}" + (f" {names[m]}" if 0 <= m < len(names) else "")
    fig.suptitle(f"{Path(path).name}: episode {index} ({length} steps{label})")
    for row, (key, value, layout) in enumerate(images):
        picks = np.linspace(0, length - 1, columns).round().astype(int)
        for col, t in enumerate(picks):
            ax = fig.add_subplot(grid[row, col])
            ax.imshow(_as_hwc(value[t], layout), cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{'/'.join(key)} t={t}", fontsize=7)
    steps = np.arange(length)
    for row, key in enumerate(traces, start=len(images)):
        ax = fig.add_subplot(grid[row, :])
        values = data[key].reshape(length, -1).double().numpy()
        for j in range(values.shape[1]):
            ax.plot(steps, values[:, j], lw=1, label=f"[{j}]")
        ax.set_ylabel("/".join(key), fontsize=8)
        ax.tick_params(labelsize=7)
        if 1 < values.shape[1] <= 10:
            ax.legend(fontsize=6, ncol=values.shape[1], loc="upper right")
    if traces:
        ax.set_xlabel("step")
    target = Path(out) if out is not None else Path(path).with_suffix(f".episode{index}.png")
    fig.savefig(target, dpi=90)
    return target


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (1 if a file could not be read)."""
    parser = argparse.ArgumentParser(
        prog="infogail-demos", description="Inspect MCAP demonstration files."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    info_p = sub.add_parser("info", help="summary: episodes, steps, keys, modes, metadata")
    info_p.add_argument("files", nargs="+")
    info_p.add_argument("--json", action="store_true", help="print JSON instead of text")
    check_p = sub.add_parser("check", help="read every byte; report any damage")
    check_p.add_argument("files", nargs="+")
    view_p = sub.add_parser("view", help="draw an episode's frames and action/aux traces (PNG)")
    view_p.add_argument("file")
    view_p.add_argument("--episode", type=int, default=None, help="episode id (default: first)")
    view_p.add_argument("--out", default=None, help="PNG path (default: FILE.episode<N>.png)")
    view_p.add_argument("--frames", type=int, default=8, help="frames per image key (8)")
    view_p.add_argument(
        "--keys", nargs="+", default=None, help="trace keys, e.g. action next/reward"
    )
    args = parser.parse_args(argv)
    if args.command == "view":
        try:
            target = view_episode(
                args.file, episode=args.episode, out=args.out, frames=args.frames, keys=args.keys
            )
        except (DemoFormatError, OSError, ValueError, KeyError) as err:
            print(f"infogail-demos: error: {err}", file=sys.stderr)
            return 1
        print(f"wrote {target}")
        return 0
    status = 0
    reports = []
    for index, path in enumerate(args.files):
        try:
            info = demo_info(path, verify=args.command == "check")
        except (DemoFormatError, OSError) as err:
            print(f"infogail-demos: error: {err}", file=sys.stderr)
            status = 1
            continue
        if args.command == "check":
            if info.truncated:
                print(
                    f"truncated {info.path}: {info.truncation}; {info.episodes} complete "
                    f"episodes, {info.lost_episodes} lost"
                )
                status = 1
            else:
                print(f"ok {info.path}: {info.episodes} episodes, {info.steps} steps")
        elif args.json:
            reports.append(_as_json(info))
        else:
            if index:
                print()
            print(format_info(info))
    if args.command == "info" and args.json:
        print(json.dumps(reports if len(args.files) > 1 else (reports or [None])[0], indent=2))
    return status


if __name__ == "__main__":
    raise SystemExit(main())

"""``infogail-demos``: inspect and verify MCAP demonstration files.

``info FILE...`` prints episodes, steps, keys (dtype, shape), modes (episodes per mode) and the
metadata; ``check FILE...`` reads every byte and reports damage (exit status 1 if any).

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
import sys
from typing import Any

from infogail_trl.data import DemoFormatError, DemoInfo, demo_info

__all__ = ["format_info", "main"]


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
        extra = f"  (Foxglove: {info.image_keys[key]})" if key in info.image_keys else ""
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
    args = parser.parse_args(argv)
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

"""``infogail-record``: run a scripted expert and write its demonstrations to an MCAP file.

Example:
    >>> import tempfile
    >>> from infogail_trl.cli.record import main
    >>> out = tempfile.mkdtemp() + "/circles.mcap"
    >>> main(["--env", "circles", "--episodes-per-mode", "1", "--horizon", "8", "--out", out])
    ... # doctest: +ELLIPSIS
    wrote ...circles.mcap: 3 episodes, 24 steps, ...
    0
"""

from __future__ import annotations

import argparse
import sys

import infogail_trl.tasks.driving  # noqa: F401  (registers the pass and turn recorders)
from infogail_trl.data import (
    DemoFormatError,
    available_recorders,
    demo_info,
    get_recorder,
    record_demos,
)

__all__ = ["main"]


def _parser(env: str) -> argparse.ArgumentParser:
    recorder = get_recorder(env)
    parser = argparse.ArgumentParser(
        prog="infogail-record",
        description="Run a scripted expert in its environment and write the episodes to an "
        "MCAP demonstration file (format: docs/demo_format.md).",
    )
    parser.add_argument(
        "--env",
        choices=available_recorders(),
        default=env,
        help=f"environment with a scripted expert (default: {env})",
    )
    parser.add_argument("--out", required=True, help="the .mcap file to write")
    parser.add_argument(
        "--compression",
        choices=["auto", "zstd", "lz4", "none"],
        default="auto",
        help="chunk compression (default: auto = lz4 for camera frames, zstd otherwise)",
    )
    parser.add_argument(
        "--chunk-size", type=int, default=1 << 20, help="chunk size in bytes (default: 1 MiB)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing file")
    parser.add_argument(
        "--human",
        action="store_true",
        help="drive the demonstrations yourself in a pygame window (10 Hz, keyboard or gamepad)",
    )
    group = parser.add_argument_group(f"{env} options ({recorder.description})")
    for option in recorder.options:
        group.add_argument(
            "--" + option.name.replace("_", "-"),
            dest=option.name,
            type=option.type,
            default=option.default,
            help=f"{option.help} (default: {option.default})",
        )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env", default="circles")
    known, _ = pre.parse_known_args(argv)
    if known.env not in available_recorders():
        _parser("circles").error(
            f"argument --env: invalid choice: {known.env!r} (choose from "
            f"{', '.join(available_recorders())})"
        )
    parser = _parser(known.env)
    args = parser.parse_args(argv)
    recorder = get_recorder(args.env)
    config = {option.name: getattr(args, option.name) for option in recorder.options}
    try:
        if args.human:
            from infogail_trl.recording import record_human_with_options

            path, _ = record_human_with_options(
                args.env,
                args.out,
                config,
                overwrite=args.overwrite,
                compression=args.compression,
            )
        else:
            path = record_demos(
                args.out,
                env=args.env,
                compression=args.compression,
                chunk_size=args.chunk_size,
                overwrite=args.overwrite,
                **config,
            )
        info = demo_info(path)
    except (FileExistsError, ValueError, DemoFormatError) as err:
        print(f"infogail-record: error: {err}", file=sys.stderr)
        return 1
    modes = ", ".join(f"{name or label}: {n}" for (label, name), n in sorted(info.modes.items()))
    print(
        f"wrote {path}: {info.episodes} episodes, {info.steps} steps, "
        f"{info.file_size / 1e6:.2f} MB ({', '.join(info.compressions)}); modes {modes}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The progress log of ``infogail-reproduce`` (stderr, seconds since the command started)."""

from __future__ import annotations

import sys
import time

START = [time.perf_counter()]


def log_progress(message: str) -> None:
    elapsed = time.perf_counter() - START[0]
    print(f"[infogail-reproduce {elapsed:.0f} s] {message}", file=sys.stderr, flush=True)

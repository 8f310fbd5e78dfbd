"""``torch_threads``: hold torch's intra-op thread count at a run's ``threads``, then restore it."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

__all__ = ["torch_threads"]


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """Hold torch's intra-op threads at ``threads`` (a run's ``threads``), restored after.

    Closing a torchrl batched env (``SerialEnv``) or multi-process collector sets torch's thread
    count back up towards the count torchrl saw at its import (``torchrl._THREAD_POOL_INIT``:
    all cores, where torchrl was imported before any ``set_num_threads``), so a run's later
    steps (e.g. its evaluation, after the trainer's env is closed) would run on every core. On
    a 2-core machine that made a quick run 3-6x slower (measured: BC run 34 s on 2 threads vs
    5 s on 1). Capping torchrl's restore value for the duration keeps the config's count; both
    are restored on exit.

    Example:
        >>> import torch, torchrl
        >>> before = (torch.get_num_threads(), torchrl._THREAD_POOL_INIT)
        >>> with torch_threads(1):
        ...     torch.get_num_threads(), torchrl._THREAD_POOL_INIT
        (1, 1)
        >>> (torch.get_num_threads(), torchrl._THREAD_POOL_INIT) == before
        True
    """
    import torchrl

    saved = (torch.get_num_threads(), getattr(torchrl, "_THREAD_POOL_INIT", None))
    torch.set_num_threads(int(threads))
    if saved[1] is not None:
        torchrl._THREAD_POOL_INIT = int(threads)
    try:
        yield
    finally:
        torch.set_num_threads(saved[0])
        if saved[1] is not None:
            torchrl._THREAD_POOL_INIT = saved[1]

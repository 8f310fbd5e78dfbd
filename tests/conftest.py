"""Shared test set-up: one torch thread (the CPU is shared) and a seeded global generator."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread_and_seed() -> None:
    # Per test, not per session: closing a torchrl ParallelEnv raises the thread count again.
    torch.set_num_threads(1)
    torch.manual_seed(0)

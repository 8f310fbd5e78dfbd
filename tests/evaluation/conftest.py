"""Shared data of the evaluation tests: circles expert demonstrations."""

from __future__ import annotations

import pytest
from tensordict import TensorDict

from infogail_trl.experts import collect_circles_demos


@pytest.fixture(scope="module")
def demos() -> TensorDict:
    return collect_circles_demos(episodes_per_mode=8, horizon=128, seed=0)

"""InfoGAILTrainer's per-step wall times (``time/<step>`` stats, ``trainer.step_times``)."""

from __future__ import annotations

import pytest
from test_trainer import demos, small_trainer  # noqa: F401 (demos: the module's fixture)

STEPS = ("collect", "critic", "posterior", "rewards", "policy")


def test_an_iteration_reports_the_time_of_each_step(demos):  # noqa: F811
    trainer = small_trainer(demos, "env.n_envs=2")
    assert trainer.step_times == {}
    stats = trainer.train_iteration()
    times = {step: stats[f"time/{step}"] for step in STEPS}
    assert all(t > 0 for t in times.values()), times
    assert sum(times.values()) <= stats["iteration_time"], (times, stats["iteration_time"])
    assert trainer.step_times == pytest.approx(times)
    second = trainer.train_iteration()  # each iteration's own times, not a running sum
    assert sum(second[f"time/{s}"] for s in STEPS) <= second["iteration_time"]

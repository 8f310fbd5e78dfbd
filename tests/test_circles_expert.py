"""Tests of the scripted three-mode expert (infogail_trl/experts/circles.py)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from infogail_trl.experts import (
    DEFAULT_CIRCLE_MODES,
    CircleMode,
    CirclesExpert,
    collect_circles_demos,
)
from infogail_trl.experts.circles import circle_steps_per_loop

EPISODES = 4
HORIZON = 128


@pytest.fixture(scope="module")
def demos() -> TensorDict:
    return collect_circles_demos(episodes_per_mode=EPISODES, horizon=HORIZON, seed=0)


def _positions(demos: TensorDict) -> torch.Tensor:
    """Positions ``[episodes, horizon + 1, 2]``: the start, then one per step."""
    start = demos["observation"][:, :1, -2:]
    return torch.cat([start, demos["next", "observation"][..., -2:]], dim=1)


def test_demo_layout(demos):
    n = EPISODES * len(DEFAULT_CIRCLE_MODES)
    assert demos.shape == (n, HORIZON)
    for key in ("observation", "action", "mode", ("next", "observation"), ("next", "done")):
        assert key in demos.keys(True)
    assert demos["mode"].dtype == torch.long
    assert demos["mode"][:, 0].tolist() == torch.arange(3).repeat_interleave(EPISODES).tolist()
    torch.testing.assert_close(demos["action"].norm(dim=-1), torch.ones(n, HORIZON))
    # One episode per row: done only at the horizon.
    assert demos["next", "done"][:, -1].all() and not demos["next", "done"][:, :-1].any()


def test_modes_never_mix_within_an_episode(demos):
    mode = demos["mode"]
    assert torch.equal(mode, mode[:, :1].expand_as(mode))
    assert set(mode.unique().tolist()) == {0, 1, 2}


@pytest.mark.parametrize("index", range(len(DEFAULT_CIRCLE_MODES)))
def test_each_mode_stays_on_its_circle(demos, index):
    mode = DEFAULT_CIRCLE_MODES[index]
    pos = _positions(demos[demos["mode"][:, 0] == index])
    centre = torch.tensor([0.0, mode.centre_y])
    error = ((pos - centre).norm(dim=-1) - mode.radius).abs()
    assert error.mean() < 0.1 * mode.radius
    assert error.max() < 0.25 * mode.radius
    # Wrong circles are far: the other modes' radial error is large on these positions.
    for j, other in enumerate(DEFAULT_CIRCLE_MODES):
        if j != index:
            c = torch.tensor([0.0, other.centre_y])
            assert ((pos - c).norm(dim=-1) - other.radius).abs().mean() > 3 * error.mean()


@pytest.mark.parametrize("index", range(len(DEFAULT_CIRCLE_MODES)))
def test_turning_direction_and_loops(demos, index):
    mode = DEFAULT_CIRCLE_MODES[index]
    pos = _positions(demos[demos["mode"][:, 0] == index])
    offset = pos - torch.tensor([0.0, mode.centre_y])
    angle = torch.atan2(offset[..., 1], offset[..., 0])
    step = torch.remainder(angle[:, 1:] - angle[:, :-1] + torch.pi, 2 * torch.pi) - torch.pi
    # Every episode winds around the centre in the mode's direction, by the expected amount.
    winding = step.sum(-1) * mode.turn
    loops = HORIZON / circle_steps_per_loop(mode, 0.02)
    assert (winding > 0).all()
    torch.testing.assert_close(
        winding / (2 * torch.pi), torch.full_like(winding, loops), atol=0.15, rtol=0.1
    )
    # Almost every single step turns the right way.
    assert (step * mode.turn > 0).float().mean() > 0.9


def test_noise_and_seed():
    a = collect_circles_demos(episodes_per_mode=1, horizon=16, seed=0)
    b = collect_circles_demos(episodes_per_mode=1, horizon=16, seed=0)
    c = collect_circles_demos(episodes_per_mode=1, horizon=16, seed=1)
    assert torch.equal(a["action"], b["action"])
    assert not torch.allclose(a["action"], c["action"])
    quiet = CirclesExpert(heading_noise=0.0)
    td = TensorDict(observation=torch.zeros(3, 10), mode=torch.arange(3), batch_size=[3])
    clean = quiet(td.clone())["action"]
    torch.testing.assert_close(clean, quiet.direction(torch.zeros(3, 2), torch.arange(3)))
    noisy = CirclesExpert(heading_noise=0.5, seed=0)(td.clone())["action"]
    assert not torch.allclose(noisy, clean)


def test_expert_reads_mode_of_any_batch_shape():
    expert = CirclesExpert(seed=0)
    td = TensorDict(
        observation=torch.zeros(2, 3, 10),
        mode=torch.ones(2, 3, 1, dtype=torch.long),
        batch_size=[2, 3],
    )
    assert expert(td)["action"].shape == (2, 3, 2)


@pytest.mark.parametrize("bad", [-1, 3, 7])
def test_bad_mode_label(bad):
    expert = CirclesExpert()
    td = TensorDict(observation=torch.zeros(2, 10), mode=torch.tensor([0, bad]), batch_size=[2])
    with pytest.raises(ValueError, match=r"mode labels must lie in \[0, 2\]"):
        expert(td)


def test_bad_arguments():
    with pytest.raises(ValueError, match="at least one mode"):
        CirclesExpert(modes=())
    with pytest.raises(ValueError, match="bad mode"):
        CirclesExpert(modes=(CircleMode("x", centre_y=0.1, radius=0.1, turn=0),))
    with pytest.raises(ValueError, match="bad mode"):
        CirclesExpert(modes=(CircleMode("x", centre_y=0.0, radius=-1.0, turn=1),))
    with pytest.raises(ValueError, match="episodes_per_mode"):
        collect_circles_demos(episodes_per_mode=0)
    td = TensorDict(observation=torch.zeros(2, 9), mode=torch.zeros(2), batch_size=[2])
    with pytest.raises(ValueError, match=r"\(2, 9\)"):
        CirclesExpert()(td)


def test_custom_modes():
    modes = (CircleMode("big_right", centre_y=-0.5, radius=0.5, turn=-1),)
    d = collect_circles_demos(episodes_per_mode=2, horizon=64, expert=CirclesExpert(modes=modes))
    pos = _positions(d)
    err = ((pos - torch.tensor([0.0, -0.5])).norm(dim=-1) - 0.5).abs()
    assert d.shape == (2, 64) and err.mean() < 0.05

"""infogail_trl.evaluation.circles: circle fit and the circles task's mode metrics."""

from __future__ import annotations

import json
import math

import pytest
import torch
from torchrl.envs import TransformedEnv

from infogail_trl.envs import CirclesEnv
from infogail_trl.evaluation import (
    DEGENERATE_RADIUS,
    REQUIRED_METRICS,
    circle_mode_metrics,
    evaluate_circles,
    fit_circle,
    trajectory_positions,
)
from infogail_trl.experts import DEFAULT_CIRCLE_MODES
from infogail_trl.modules import make_policy, make_posterior
from infogail_trl.transforms import LatentCode


def test_fit_circle_recovers_noisy_circle():
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1.5 * math.pi, 100)
    centres = torch.tensor([[0.3, -0.7], [-2.0, 1.0]])
    radii = torch.tensor([0.25, 1.5])
    pts = centres[:, None] + radii[:, None, None] * torch.stack([t.cos(), t.sin()], -1)
    pts = pts + 0.005 * torch.randn(pts.shape, generator=g)
    centre, radius, res = fit_circle(pts)
    assert centre.shape == (2, 2) and radius.shape == (2,) and res.shape == (2,)
    torch.testing.assert_close(centre, centres, atol=0.01, rtol=0)
    torch.testing.assert_close(radius, radii, atol=0.01, rtol=0)
    assert (res > 0.002).all() and (res < 0.01).all()


def test_fit_circle_degenerate_lines():
    t = torch.arange(50.0)[:, None]
    line = torch.cat([t * 0.02, 0.3 - t * 0.01], -1)
    point = torch.zeros(50, 2)
    centre, radius, res = fit_circle(torch.stack([line, point]))
    assert torch.isfinite(centre).all() and torch.isfinite(radius).all()
    assert torch.isfinite(res).all()
    assert (radius == DEGENERATE_RADIUS).all()
    assert res.max() < 1e-5
    with pytest.raises(ValueError, match=r"\[\.\.\., T, 2\]"):
        fit_circle(torch.zeros(4, 3))


def test_expert_trajectories_reproduce_all_modes(demos):
    positions, mode = trajectory_positions(demos), demos["mode"][:, 0]
    assert positions.shape == (24, 129, 2)
    m = circle_mode_metrics(positions, mode, DEFAULT_CIRCLE_MODES, num_codes=3)
    assert m["modes_reproduced"] == 3
    assert m["code_consistency"] == 1.0
    assert m["code_to_mode"] == [0, 1, 2]
    assert m["none_share"] == 0.0
    assert m["circle_fit_error"] < 0.02
    json.dumps(m)  # plain python values only

    # Relabelled codes: the matching undoes the permutation.
    perm = torch.tensor([1, 2, 0])
    m = circle_mode_metrics(positions, perm[mode], num_codes=3)
    assert m["code_consistency"] == 1.0 and m["modes_reproduced"] == 3
    assert m["code_to_mode"] == [2, 0, 1]


def test_gail_like_mixture_is_near_chance(demos):
    positions, mode = trajectory_positions(demos), demos["mode"][:, 0]
    # Every code runs the same mixture: within each mode, episode j gets code j % 3, so each
    # code holds equally many episodes of every mode.
    assert mode.tolist() == [0] * 8 + [1] * 8 + [2] * 8
    code = (torch.arange(24) % 8) % 3
    m = circle_mode_metrics(positions, code, num_codes=3)
    assert 1 / 3 - 1e-6 <= m["code_consistency"] <= 0.5
    assert m["modes_reproduced"] == 0
    # Trajectories themselves are still good circles: the fit error does not see the codes.
    assert m["circle_fit_error"] < 0.02


def test_straight_lines_are_none():
    t = torch.arange(129.0)[None, :, None] * 0.02
    headings = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, -0.8]])[:, None]
    lines = t * headings  # [3, 129, 2]
    m = circle_mode_metrics(lines, torch.arange(3), num_codes=3)
    assert m["none_share"] == 1.0
    assert m["trajectory_mode"] == [-1, -1, -1]
    assert m["modes_reproduced"] == 0 and m["code_consistency"] == 0.0
    assert m["code_to_mode"] == [-1, -1, -1]
    assert math.isfinite(m["circle_fit_error"]) and m["circle_fit_error"] > 0.1


def test_wrong_circle_is_none_and_fit_error_grows(demos):
    # A circle of radius 0.3 centred at (0.3, 0): no expert mode within tolerance 0.5? Its error
    # to small_left is (|(0.3,-0.2)| + 0.1) / 0.2 > 2, so it is "none"; fit error is large.
    t = torch.linspace(0, 2 * math.pi, 129)
    wrong = torch.stack([0.3 - 0.3 * t.cos(), 0.3 * t.sin()], -1)[None].expand(3, -1, -1)
    m = circle_mode_metrics(wrong, torch.arange(3), num_codes=3)
    assert m["none_share"] == 1.0
    expert = circle_mode_metrics(trajectory_positions(demos), demos["mode"][:, 0], num_codes=3)
    assert m["circle_fit_error"] > 5 * expert["circle_fit_error"]


def test_circle_mode_metrics_errors():
    pos = torch.zeros(4, 10, 2)
    with pytest.raises(ValueError, match="code_index"):
        circle_mode_metrics(pos, torch.arange(3), num_codes=3)
    with pytest.raises(ValueError, match="num_codes=2"):
        circle_mode_metrics(pos, torch.arange(4), num_codes=2)
    with pytest.raises(ValueError, match=r"\[n_traj, T, 2\]"):
        circle_mode_metrics(torch.zeros(4, 10), torch.arange(4), num_codes=4)


def test_evaluate_circles_json(demos):
    latent = LatentCode(3)
    factory = lambda n: TransformedEnv(CirclesEnv(batch_size=n, horizon=32), LatentCode(3))  # noqa: E731
    policy = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
    posterior = make_posterior(observation_dim=10, action_dim=2, latent_dim=3)
    m = evaluate_circles(
        policy=policy,
        posterior=posterior,
        env_factory=factory,
        latent=latent,
        expert=demos,
        episodes_per_code=2,
        steps=32,
    )
    for key in (*REQUIRED_METRICS, "circle_fit_error", "code_to_mode"):
        assert key in m
    assert isinstance(m["posterior_accuracy"], float)
    assert len(m["code_to_mode"]) == 3 and len(m["trajectory_mode"]) == 6
    json.loads(json.dumps(m, allow_nan=False))
    bc = evaluate_circles(
        policy=policy,
        posterior=None,
        env_factory=factory,
        latent=latent,
        expert=demos,
        episodes_per_code=1,
        steps=32,
        return_positions=True,
    )
    assert bc["posterior_accuracy"] is None
    assert bc["positions"].shape == (3, 33, 2)

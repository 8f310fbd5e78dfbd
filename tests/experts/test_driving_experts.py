"""The scripted driving experts: per-demo parameters, correlated noise, success, outcomes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from infogail_trl.envs.driving import EGO_DIM, EGO_FIELDS, PassEnv, TrafficEnv, TurnEnv
from infogail_trl.experts.driving import (
    OUNoise,
    PassExpert,
    TrafficExpert,
    TurnExpert,
    expert_rollouts,
    make_driving_expert,
    measure_expert_success,
    pass_side,
    run_expert_episode,
    turn_lane,
)

SMALL = {"observation": {"width": 32, "height": 16}}


def test_ou_noise_is_correlated_and_resets():
    noise = OUNoise(theta=0.3, sigma=[0.1, 0.1], rng=np.random.default_rng(0))
    x = np.stack([noise.sample() for _ in range(4000)])[:, 0]
    lag1 = np.corrcoef(x[:-1], x[1:])[0, 1]
    assert lag1 == pytest.approx(0.7, abs=0.05)  # 1 - theta
    assert x.std() == pytest.approx(0.1 / np.sqrt(1 - 0.7**2), rel=0.15)
    noise.reset()
    np.testing.assert_array_equal(noise.state, 0.0)
    with pytest.raises(ValueError, match="theta"):
        OUNoise(theta=0.0, sigma=0.1, rng=np.random.default_rng(0))


@pytest.mark.parametrize(
    "env_cls, expert_cls, mode",
    [
        (PassEnv, PassExpert, 0),
        (PassEnv, PassExpert, 1),
        (TurnEnv, TurnExpert, 0),
        (TurnEnv, TurnExpert, 1),
    ],
)
def test_each_mode_succeeds_on_its_side(env_cls, expert_cls, mode):
    env = env_cls(config=SMALL)
    for seed in range(2):
        result = run_expert_episode(env, expert_cls(mode=mode, seed=seed), seed=seed)
        assert result.success, result
        assert result.steps == 100 and result.mode_followed == mode
        assert not result.crashed and not result.offroad


def test_traffic_expert_drives_the_whole_episode_without_crashing():
    env = TrafficEnv(config={**SMALL, "duration": 20.0, "vehicles_count": 12})
    speeds = []
    result = run_expert_episode(
        env,
        TrafficExpert(mode=0, seed=1),
        seed=1,
        on_step=lambda obs, action: speeds.append(obs["ego"][EGO_FIELDS.index("speed")]),
    )
    assert result.success and result.steps == 200 and not result.crashed
    assert np.mean(speeds) > 15.0  # it drives, at the traffic's pace or faster


def test_parameters_are_drawn_per_demonstration_within_their_ranges():
    env = PassEnv(config=SMALL)
    env.reset(seed=0)
    expert = PassExpert(mode=0, seed=3)
    draws = [expert.reset(env) for _ in range(20)]
    for name, (low, high) in PassExpert.RANGES.items():
        values = [d[name] for d in draws]
        assert all(low <= v <= high for v in values) and len(set(values)) == 20
    fixed = PassExpert(mode=0, seed=3, params={"speed": [26.0, 26.0]})
    assert fixed.reset(env)["speed"] == 26.0


def test_actions_are_bounded_noisy_and_seeded():
    env = PassEnv(config=SMALL)

    def actions(seed):
        env.reset(seed=0)
        expert = PassExpert(mode=1, seed=seed)
        expert.reset(env)
        out = []
        for _ in range(20):
            out.append(expert(env))
            env.step(out[-1])
        return np.stack(out)

    a, b, c = actions(0), actions(0), actions(1)
    assert a.dtype == np.float32 and np.abs(a).max() <= 1.0
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_bad_mode_and_parameter_names_are_errors():
    with pytest.raises(ValueError, match="mode must be in 0..1 \\(left, right\\)"):
        PassExpert(mode=2)
    with pytest.raises(ValueError, match="unknown parameter 'gap'"):
        TurnExpert(mode=0, params={"gap": [1, 2]})
    with pytest.raises(ValueError, match="no expert for scenario 'circles'"):
        make_driving_expert("circles", mode=0)


def _ego(dx, dy, x=None, lane=None):
    ego = np.zeros((len(dx), EGO_DIM))
    ego[:, 6], ego[:, 7] = dx, dy
    if x is not None:
        ego[:, 0], ego[:, 4] = x, lane
    return ego


def test_pass_side_and_turn_lane_read_the_ego_vectors():
    dx = [20.0, 3.0, -1.0, -8.0]
    assert pass_side(_ego(dx, [0, 4, 4, 4])) == 0  # the car was on the ego's right
    assert pass_side(_ego(dx, [0, -4, -4, -4])) == 1
    assert pass_side(_ego(dx, [0, 4, -4, 0])) == -1  # crossed in front of it
    assert pass_side(_ego([20.0, 10.0, 5.0, 1.0], [0, 4, 4, 4])) == -1  # never got past
    x = np.linspace(0, 200, 40)
    assert turn_lane(_ego(np.zeros(40), np.zeros(40), x, np.ones(40)), curve_x=60) == 1
    lanes = (np.arange(40) % 2).astype(float)
    assert turn_lane(_ego(np.zeros(40), np.zeros(40), x, lanes), curve_x=60) == -1
    with pytest.raises(ValueError, match="ego must be"):
        pass_side(np.zeros((3, 2)))


def test_measure_expert_success_resumes_from_its_file(tmp_path):
    out = tmp_path / "success.jsonl"
    first = measure_expert_success("turn", episodes_per_mode=1, out=out, env_config=SMALL)
    assert first["modes"]["inner"]["episodes"] == 1
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == 2
    second = measure_expert_success("turn", episodes_per_mode=2, out=out, env_config=SMALL)
    rows2 = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows2) == 4 and rows2[:2] == rows  # only the two new episodes ran
    assert second["modes"]["outer"]["episodes"] == 2
    assert second["modes"]["outer"]["success_rate"] == 1.0


def test_expert_rollouts_drive_the_scenarios_a_policy_is_evaluated_on():
    """Table 2's expert row: the scenario of env ``i`` of a torchrl batch seeded with s0."""
    import torch

    from infogail_trl.envs.driving import GYM_IDS
    from infogail_trl.tasks.driving import _vector_env

    config = {**SMALL, "duration": 3.0, "vehicles_count": 8}
    batch = _vector_env(GYM_IDS["traffic"], config, 3, None)
    batch.set_seed(1000)
    first = batch.reset()["ego"]
    batch.close()
    env = TrafficEnv(config=config)
    for i in range(3):
        env.reset(seed=1000 + i)
        obs, _ = env.reset()
        torch.testing.assert_close(torch.as_tensor(obs["ego"]), first[i])
    rows = expert_rollouts("traffic", env_seeds=[1000, 1001, 1002], env_config=config)
    assert [r.seed for r in rows] == [1000, 1001, 1002]
    assert all(r.steps == 30 and not r.crashed for r in rows)
    # x travelled: about 3 s at 20-30 m/s
    assert all(50 < r.distance < 100 for r in rows), [r.distance for r in rows]
    again = expert_rollouts("traffic", env_seeds=[1001], env_config=config)
    assert again[0].distance == rows[1].distance  # seeded: the same episode

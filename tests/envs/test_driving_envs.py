"""The highway-env driving scenarios: frames, aux, termination, seeds, torchrl specs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

import infogail_trl.envs  # noqa: F401  (registers the ids)
from infogail_trl.envs.driving import AUX_DIM, EGO_FIELDS, GYM_IDS, STEERING_RANGE, PassEnv
from infogail_trl.tasks.driving import make_driving_env

SMALL = {"observation": {"width": 64, "height": 40}}
SCENARIOS = ["pass", "turn", "traffic"]


def _make(scenario: str, **config) -> gym.Env:
    return gym.make(GYM_IDS[scenario], config={**SMALL, "vehicles_count": 5, **config})


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_frames_are_rendered_not_black(scenario):
    env = gym.make(GYM_IDS[scenario])  # the default 110 x 200 frame
    obs, _ = env.reset(seed=0)
    frames = [obs["pixels"]]
    for _ in range(5):
        obs, *_ = env.step(np.zeros(2, np.float32))
        frames.append(obs["pixels"])
    for frame in frames:
        assert frame.shape == (3, 110, 200) and frame.dtype == np.uint8  # channels first
        black = (frame.max(axis=0) < 10).mean()
        assert black < 0.01, f"{scenario}: {black:.1%} black pixels"
        assert 60 < frame.mean() < 200 and frame.std() > 5  # grey road, white lines, cars
    # the ego (yellow-green) is drawn, and the view follows it (frames differ)
    yellow = (frames[0][0] > 150) & (frames[0][1] > 150) & (frames[0][2] < 100)
    assert yellow.sum() > 5
    assert np.all([f.dtype == np.uint8 for f in frames])
    env.close()


def test_hwc_layout_is_the_same_frame_channels_last():
    obs = {}
    for layout in ("CHW", "HWC"):
        env = _make("pass", observation={**SMALL["observation"], "layout": layout})
        expected = (3, 40, 64) if layout == "CHW" else (40, 64, 3)
        assert env.observation_space["pixels"].shape == expected
        obs[layout] = env.reset(seed=3)[0]["pixels"]
        assert env.observation_space["pixels"].contains(obs[layout])
        env.close()
    assert obs["HWC"].flags.c_contiguous and obs["CHW"].flags.c_contiguous
    np.testing.assert_array_equal(obs["HWC"], obs["CHW"].transpose(1, 2, 0))
    with pytest.raises(ValueError, match="layout.*must be one of \\('CHW', 'HWC'\\), got 'hwc'"):
        PassEnv(config={"observation": {"layout": "hwc"}})
    with pytest.raises(ValueError, match="layout.*must be 'CHW' here"):
        make_driving_env("pass", config={"observation": {"layout": "HWC"}})


def test_aux_holds_speed_previous_actions_and_crash_flag():
    env = _make("pass", lead_gap=[8.0, 8.0], lead_speed=[10.0, 10.0])
    obs, _ = env.reset(seed=0)
    assert obs["aux"].shape == (AUX_DIM,)
    np.testing.assert_array_equal(obs["aux"][1:], 0.0)
    a1, a2 = np.array([0.5, 0.1], np.float32), np.array([2.0, -0.2], np.float32)  # a2 clipped
    obs, *_ = env.step(a1)
    np.testing.assert_allclose(obs["aux"][1:5], [0.5, 0.1, 0.0, 0.0])
    obs, *_ = env.step(a2)
    np.testing.assert_allclose(obs["aux"][1:5], [1.0, -0.2, 0.5, 0.1])
    speed = env.unwrapped.vehicle.speed
    assert obs["aux"][0] == pytest.approx(speed / 30.0)
    assert obs["ego"][EGO_FIELDS.index("speed")] == pytest.approx(speed)
    terminated = False
    for _ in range(30):  # straight into the slow lead car 8 m ahead
        obs, _, terminated, truncated, _ = env.step(np.array([1.0, 0.0], np.float32))
        if terminated:
            break
    assert terminated and env.unwrapped.vehicle.crashed and obs["aux"][-1] == 1.0


def test_off_road_terminates_and_steering_is_narrow():
    env = _make("turn")
    env.reset(seed=0)
    assert env.unwrapped.action_type.steering_range[1] == pytest.approx(STEERING_RANGE)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):  # straight on: leaves the road at the curve
        _, _, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
        steps += 1
    assert terminated and not truncated and not env.unwrapped.vehicle.on_road
    assert steps < 100


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_episode_ends_after_exactly_duration_steps(scenario):
    env = _make(scenario, duration=1.2)
    env.reset(seed=0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated) and steps < 20:
        _, _, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
        steps += 1
    assert truncated and not terminated and steps == 12


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_an_episode_seed_reproduces_the_episode(scenario):
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (15, 2)).astype(np.float32)

    def episode(seed):
        env = _make(scenario)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for a in actions:
            out.append(env.step(a)[0])
        env.close()
        return out

    a, b, c = episode(7), episode(7), episode(8)
    for x, y in zip(a, b, strict=True):
        for key in ("pixels", "aux", "ego"):
            np.testing.assert_array_equal(x[key], y[key])
    assert not all(np.array_equal(x["ego"], y["ego"]) for x, y in zip(a, c, strict=True))


def test_reset_draws_new_scenes_and_keeps_one_viewer():
    env = PassEnv(config=SMALL)
    viewer = env.observation_type.viewer
    egos = [env.reset(seed=s)[0]["ego"] for s in range(4)]
    assert env.observation_type.viewer is viewer
    assert len({float(e[EGO_FIELDS.index("other_dx")]) for e in egos}) == 4


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="observation.*PixelsAux"):
        PassEnv(config={"observation": {"type": "Kinematics"}})
    with pytest.raises(TypeError, match="config\\['action'\\] must be a dict"):
        PassEnv(config={"action": "ContinuousAction"})


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_check_env_specs_gymenv_and_transforms(scenario):
    env = make_driving_env(scenario, config={**SMALL, "vehicles_count": 5}, seed=0)
    check_env_specs(env)
    td = env.rollout(4)
    assert td["pixels"].shape == (4, 3, 40, 64) and td["pixels"].dtype == torch.uint8
    assert td["pixels_small"].shape == (4, 3, 50, 50) and td["pixels_small"].dtype == torch.uint8
    assert td["aux"].shape == (4, AUX_DIM)
    env.close()


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_env_batch_is_one_gymnasium_vector_env(scenario):
    from torchrl.envs.libs.gym import GymWrapper

    env = make_driving_env(scenario, config={**SMALL, "vehicles_count": 5}, seed=0, batch_size=3)
    assert env.batch_size == (3,)
    assert isinstance(env.base_env, GymWrapper)
    assert isinstance(env.base_env._env, gym.vector.SyncVectorEnv)
    check_env_specs(env)
    td = env.rollout(3, break_when_any_done=False)
    assert td["pixels"].shape == (3, 3, 3, 40, 64) and td["pixels_small"].shape[-3:] == (3, 50, 50)
    env.close()


def _batch_rollout(seed: int, actions: torch.Tensor, steps: int) -> tuple[list, list]:
    """``(ego before each step, done of each step)`` of a batch of 2 pass envs."""
    env = make_driving_env("pass", config=SMALL, seed=seed, batch_size=2)
    td, egos, dones = env.reset(), [], []
    for _ in range(steps):
        egos.append(td["ego"].clone())
        td["action"] = actions
        step, td = env.step_and_maybe_reset(td)
        dones.append(step["next", "done"].squeeze(-1).clone())
    env.close()
    return egos, dones


def test_env_batch_resets_only_the_env_that_ended_and_seeds_reproduce():
    # env 0 steers off the road, env 1 brakes in its lane
    actions = torch.tensor([[0.0, 1.0], [-0.3, 0.0]])
    egos, dones = _batch_rollout(3, actions, 12)
    ended = next(t for t, d in enumerate(dones) if d.any())
    assert dones[ended].tolist() == [True, False]
    after, before = egos[ended + 1], egos[ended]
    start = egos[0][0, :2]
    assert torch.allclose(after[0, :2], start, atol=1.0)  # env 0 back at a start
    assert after[1, 0] > before[1, 0]  # env 1 drove on from where it was
    assert after[1, 0] > start[0] + 5.0
    again, _ = _batch_rollout(3, actions, 12)
    other, _ = _batch_rollout(4, actions, 12)
    assert all(torch.equal(a, b) for a, b in zip(egos, again, strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(egos, other, strict=True))


def _parallel_worker(scenario: str):
    return make_driving_env(scenario, config={**SMALL, "vehicles_count": 5})


@pytest.mark.parametrize("pair", [("pass", "turn"), ("traffic", "traffic")])
def test_check_env_specs_parallel_env(pair):
    from functools import partial

    # fork: the workers need not import torch and highway-env again (spawn takes ~15 s here)
    env = ParallelEnv(2, [partial(_parallel_worker, s) for s in pair], mp_start_method="fork")
    try:
        env.set_seed(0)
        check_env_specs(env)
        td = env.rollout(3)
        assert td["pixels_small"].shape == (2, 3, 3, 50, 50)
        assert not torch.equal(td["ego"][0], td["ego"][1])
    finally:
        env.close()


def test_traffic_reward_is_the_speed_along_the_lane():
    """Reward augmentation "drive faster" (Table 2): paid for speed along the lane, not for
    speed across it, and negative backwards."""
    env = _make("traffic", vehicles_count=0)
    env.reset(seed=0)
    base = env.unwrapped
    _, reward, *_ = env.step(np.zeros(2, np.float32))
    assert reward == pytest.approx(base.vehicle.speed / 30.0, rel=1e-3) and reward > 0.5
    # the same speed, heading 60 deg off the lane: half the reward
    base.vehicle.heading = np.pi / 3
    assert base._reward(None) == pytest.approx(0.5 * base.vehicle.speed / 30.0, rel=1e-6)
    base.vehicle.heading = np.pi
    assert base._reward(None) == pytest.approx(-base.vehicle.speed / 30.0, rel=1e-6)
    # the scale is a config key, and the info carries the named term
    env.close()
    env = _make("traffic", vehicles_count=0, lane_speed_scale=10.0)
    env.reset(seed=0)
    _, reward, *_, info = env.step(np.zeros(2, np.float32))
    assert reward == pytest.approx(env.unwrapped.vehicle.speed / 10.0, rel=1e-3)
    assert info["rewards"] == {"lane_speed": pytest.approx(reward)}
    env.close()


def test_a_process_that_rendered_a_frame_still_ends_on_sigterm(tmp_path):
    """pygame's SDL turns SIGTERM into a quit event unless told not to: `kill` must end a
    training process that has rendered frames (an env ran in it)."""
    import os
    import signal
    import subprocess
    import sys
    import textwrap
    import time

    script = tmp_path / "render_then_wait.py"
    script.write_text(
        textwrap.dedent(
            """
            import time
            import gymnasium as gym
            import infogail_trl.envs
            env = gym.make("infogail_trl/Pass-v0")
            env.reset(seed=0)
            print("rendered", flush=True)
            time.sleep(120)
            """
        )
    )
    env = {k: v for k, v in os.environ.items() if k != "SDL_NO_SIGNAL_HANDLERS"}
    proc = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stdout.readline().strip() == "rendered"
        proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert proc.returncode == -signal.SIGTERM, "the process ignored SIGTERM"
    finally:
        proc.kill()
        proc.wait()

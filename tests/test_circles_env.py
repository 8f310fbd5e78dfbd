"""Tests of CirclesEnv (infogail_trl/envs/circles.py) and its gymnasium wrapper."""

from __future__ import annotations

import functools

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from infogail_trl.envs import HISTORY, CirclesEnv, CirclesGymEnv
from infogail_trl.envs.gym_circles import GYM_ID
from infogail_trl.transforms import LatentCode


def _positions(obs: torch.Tensor) -> torch.Tensor:
    """``[..., 10]`` observations to ``[..., 5, 2]`` positions (oldest first)."""
    return obs.reshape(*obs.shape[:-1], HISTORY, 2)


@pytest.mark.parametrize("batch", [1, 8])
def test_specs(batch):
    env = CirclesEnv(batch_size=batch, horizon=16, start_noise=0.05, seed=0)
    check_env_specs(env)
    assert env.batch_size == (batch,)
    assert env.observation_spec["observation"].shape == (batch, 2 * HISTORY)
    assert env.action_spec.shape == (batch, 2)
    td = env.rollout(16)
    assert td.shape == (batch, 16)


def test_constant_speed_and_history_order():
    speed = 0.03
    env = CirclesEnv(batch_size=4, horizon=40, speed=speed, seed=0)
    # Actions of any length (and zero) all move exactly `speed`.
    scales = torch.tensor([1e-3, 0.5, 1.0, 7.0])[:, None]
    td = env.reset()
    prev = td["observation"][..., -2:]
    hist = [prev]
    last_dir = torch.zeros(4, 2)
    for t in range(12):
        action = scales * torch.randn(4, 2)
        if t == 3:
            action[0] = 0.0  # zero action: keep the previous heading
        td["action"] = action
        td = env.step(td)
        pos = td["next", "observation"][..., -2:]
        torch.testing.assert_close(
            (pos - prev).norm(dim=-1), torch.full((4,), speed), atol=1e-6, rtol=0
        )
        direction = (pos - prev) / speed
        if t == 3:
            torch.testing.assert_close(direction[0], last_dir[0], atol=1e-5, rtol=0)
        else:
            expected = action / action.norm(dim=-1, keepdim=True)
            torch.testing.assert_close(direction, expected, atol=1e-4, rtol=0)
        last_dir = direction
        prev = pos
        hist.append(pos)
        # The observation is the last five positions, oldest first.
        window = torch.stack(hist[-HISTORY:], dim=1)
        if len(hist) < HISTORY:  # before 5 steps the start position fills the history
            pad = hist[0][:, None].expand(4, HISTORY - len(hist), 2)
            window = torch.cat([pad, window], dim=1)
        torch.testing.assert_close(_positions(td["next", "observation"]), window)
        td = step_mdp(td)


def test_start_is_origin_and_first_step_heads_plus_x_on_zero_action():
    env = CirclesEnv(batch_size=2, horizon=8, speed=0.02)
    td = env.reset()
    assert torch.equal(td["observation"], torch.zeros(2, 10))
    td["action"] = torch.zeros(2, 2)
    pos = env.step(td)["next", "observation"][..., -2:]
    torch.testing.assert_close(pos, torch.tensor([[0.02, 0.0], [0.02, 0.0]]))


def test_horizon_truncation():
    env = CirclesEnv(batch_size=3, horizon=5, seed=0)
    td = env.rollout(12, break_when_any_done=False)
    truncated = td["next", "truncated"].squeeze(-1)
    expected = torch.zeros(12, dtype=torch.bool)
    expected[[4, 9]] = True
    assert torch.equal(truncated, expected.expand(3, 12))
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    assert not td["next", "terminated"].any()
    # The auto-reset puts the agent back at the origin.
    assert torch.equal(td["observation"][:, 5], torch.zeros(3, 10))
    # A rollout that stops on done stops exactly at the horizon.
    assert env.rollout(100).shape == (3, 5)


def test_partial_reset_resets_only_masked_envs():
    env = CirclesEnv(batch_size=4, horizon=50, start_noise=0.1, seed=0)
    td = step_mdp(env.rollout(6, break_when_any_done=False)[..., -1])
    before = td["observation"].clone()
    mask = torch.tensor([True, False, True, False])
    td["_reset"] = mask[:, None]
    out = env.reset(td)
    obs = out["observation"]
    assert torch.equal(obs[~mask], before[~mask])
    # Reset envs restart: all five history slots hold the (new, noisy) start.
    starts = _positions(obs[mask])
    assert torch.equal(starts, starts[:, :1].expand_as(starts))
    assert not torch.allclose(obs[mask], before[mask])
    # The step counter restarts only where reset: the others truncate 44 steps later.
    td = out
    for _ in range(44):
        td["action"] = torch.randn(4, 2)
        td = env.step(td)
        trunc = td["next", "truncated"].squeeze(-1)
        td = step_mdp(td)
    assert trunc.tolist() == [False, True, False, True]


def test_seeding_reproducible():
    def starts(seed: int | None) -> torch.Tensor:
        env = CirclesEnv(batch_size=16, horizon=8, start_noise=0.1, seed=seed)
        return env.reset()["observation"]

    assert torch.equal(starts(3), starts(3))
    assert not torch.allclose(starts(3), starts(4))
    env = CirclesEnv(batch_size=16, horizon=8, start_noise=0.1, seed=0)
    first = env.reset()["observation"]
    env.set_seed(0)
    assert torch.equal(env.reset()["observation"], first)
    assert first.std() > 0.05  # the noise is there


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"batch_size": 0}, "batch_size"),
        ({"batch_size": (2, 3)}, "batch_size"),
        ({"horizon": 0}, "horizon"),
        ({"speed": 0.0}, "speed"),
        ({"speed": -1.0}, "speed"),
        ({"start_noise": -0.1}, "start_noise"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CirclesEnv(**kwargs)


def test_positions_helper():
    obs = torch.arange(20.0).reshape(2, 10)
    assert torch.equal(CirclesEnv(batch_size=2).positions(obs), obs[:, -2:])


@pytest.mark.filterwarnings("ignore:.*Box observation space:UserWarning")
def test_gymnasium_make_and_check_env():
    env = gymnasium.make(GYM_ID, horizon=8, start_noise=0.05)
    assert isinstance(env.unwrapped, CirclesGymEnv)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=1)
    assert obs.shape == (10,) and obs.dtype == np.float32 and info == {}
    again, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs, again)
    for t in range(8):
        obs, reward, terminated, truncated, _ = env.step(np.array([0.0, 1.0], dtype=np.float32))
        assert not terminated and truncated == (t == 7)
        assert reward == 0.0
    np.testing.assert_allclose(obs[-1] - again[-1], 8 * 0.02, atol=1e-5)
    env.close()


def test_gym_step_before_reset_errors():
    with pytest.raises(RuntimeError, match="reset"):
        CirclesGymEnv().step(np.zeros(2, dtype=np.float32))


def _latent_env(batch: int = 2) -> TransformedEnv:
    return TransformedEnv(CirclesEnv(batch_size=batch, horizon=8), LatentCode(3))


def test_parallel_env_with_latent_code():
    penv = ParallelEnv(2, functools.partial(_latent_env, 2), mp_start_method="fork")
    try:
        check_env_specs(penv)
        td = penv.rollout(8)
        assert td.shape == (2, 2, 8)
        assert td["latent"].shape == (2, 2, 8, 3)
    finally:
        penv.close()


def test_step_reads_only_the_action():
    env = CirclesEnv(batch_size=2, horizon=8)
    env.reset()
    td = TensorDict(action=torch.tensor([[0.0, 1.0], [-1.0, 0.0]]), batch_size=[2])
    pos = env.step(td)["next", "observation"][..., -2:]
    torch.testing.assert_close(pos, torch.tensor([[0.0, 0.02], [-0.02, 0.0]]))

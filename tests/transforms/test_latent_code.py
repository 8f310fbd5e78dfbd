"""Tests of the LatentCode transform (infogail_trl/transforms/latent_code.py)."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from infogail_trl.envs import CirclesEnv
from infogail_trl.transforms import PRIORS, LatentCode


def _env(batch: int = 4, horizon: int = 8, latent: LatentCode | None = None, **kwargs):
    latent = latent if latent is not None else LatentCode(3, seed=0, **kwargs)
    return TransformedEnv(CirclesEnv(batch_size=batch, horizon=horizon), latent)


def _parallel_env(batch: int = 2, **kwargs) -> TransformedEnv:
    return TransformedEnv(CirclesEnv(batch_size=batch, horizon=4), LatentCode(3, **kwargs))


def _segments(codes: torch.Tensor, horizon: int) -> torch.Tensor:
    """``[batch, steps, dim]`` codes to ``[batch, episodes, horizon, dim]``."""
    b, t, d = codes.shape
    return codes.reshape(b, t // horizon, horizon, d)


# ------------------------------------------------------------------ specs


@pytest.mark.parametrize("batch", [1, 8])
@pytest.mark.parametrize("prior", PRIORS)
def test_specs_in_transformed_env(batch, prior):
    env = _env(batch, prior=prior)
    check_env_specs(env)
    spec = env.observation_spec["latent"]
    assert spec.shape == (batch, 3) and spec.dtype == torch.float32
    assert env.state_spec["latent"].shape == (batch, 3)
    td = env.rollout(8)
    assert td["latent"].shape == (batch, 8, 3)
    assert spec.is_in(td["latent"][:, 0])


def test_specs_parallel_env():
    penv = ParallelEnv(2, functools.partial(_parallel_env, 3), mp_start_method="fork")
    try:
        check_env_specs(penv)
        td = penv.rollout(4)
        assert td["latent"].shape == (2, 3, 4, 3)
        assert torch.equal(td["latent"].sum(-1), torch.ones(2, 3, 4))
    finally:
        penv.close()


def test_parallel_workers_draw_different_codes_and_seed_reproduces():
    def codes(seed: int) -> torch.Tensor:
        penv = ParallelEnv(2, functools.partial(_parallel_env, 4), mp_start_method="fork")
        try:
            penv.set_seed(seed)
            return penv.rollout(40, break_when_any_done=False)["latent"]
        finally:
            penv.close()

    a = codes(0)
    # Each worker draws its own codes (not the same sequence in every worker) ...
    assert not torch.equal(a[0], a[1])
    # ... and seeding the parallel env reproduces them.
    assert torch.equal(a, codes(0))


# ------------------------------------------------------------------ held within, redrawn across


def test_code_held_within_episode_and_redrawn_across_episodes():
    horizon, batch, episodes = 4, 16, 25
    env = _env(batch, horizon)
    td = env.rollout(horizon * episodes, break_when_any_done=False)
    codes = td["latent"]
    # The step carries the code unchanged into "next".
    assert torch.equal(td["next", "latent"], codes)
    seg = _segments(codes, horizon)
    # Constant within each episode...
    assert torch.equal(seg, seg[:, :, :1].expand_as(seg))
    # ...one-hot...
    assert torch.equal(seg.sum(-1), torch.ones(batch, episodes, horizon))
    assert set(seg.unique().tolist()) == {0.0, 1.0}
    # ...and re-drawn at each reset: consecutive episodes often differ (2/3 of the time).
    first = seg[:, :, 0].argmax(-1)
    changed = (first[:, 1:] != first[:, :-1]).float().mean()
    assert 0.5 < changed < 0.8
    # Over many episodes all three codes appear, roughly uniformly.
    freq = torch.bincount(first.flatten(), minlength=3).float() / first.numel()
    torch.testing.assert_close(freq, torch.full((3,), 1 / 3), atol=0.07, rtol=0)


def test_given_probs_respected():
    probs = [0.7, 0.2, 0.1]
    latent = LatentCode(3, probs=probs, seed=0)
    freq = latent.sample((20000,)).mean(0)
    torch.testing.assert_close(freq, torch.tensor(probs), atol=0.015, rtol=0)
    td = _env(64, 2, latent=LatentCode(3, probs=[0.0, 1.0, 0.0])).rollout(2)
    assert (td["latent"].argmax(-1) == 1).all()


def test_continuous_priors():
    uni = LatentCode(2, prior="uniform", low=-2.0, high=3.0, seed=0)
    x = uni.sample((20000,))
    assert x.shape == (20000, 2)
    assert x.min() >= -2.0 and x.max() <= 3.0
    torch.testing.assert_close(x.mean(0), torch.full((2,), 0.5), atol=0.05, rtol=0)
    torch.testing.assert_close(x.std(0), torch.full((2,), 5 / 12**0.5), atol=0.05, rtol=0)
    assert not uni.discrete
    gauss = LatentCode(2, prior="gaussian", seed=0)
    g = gauss.sample((20000,))
    torch.testing.assert_close(g.mean(0), torch.zeros(2), atol=0.03, rtol=0)
    torch.testing.assert_close(g.std(0), torch.ones(2), atol=0.03, rtol=0)
    # In an env: continuous codes are also held through the episode.
    td = _env(4, 5, latent=LatentCode(2, prior="gaussian", seed=0)).rollout(
        10, break_when_any_done=False
    )
    seg = _segments(td["latent"], 5)
    assert torch.equal(seg, seg[:, :, :1].expand_as(seg))
    assert not torch.equal(seg[:, 0, 0], seg[:, 1, 0])


def test_seeding():
    a = LatentCode(3, seed=5).sample((50,))
    assert torch.equal(a, LatentCode(3, seed=5).sample((50,)))
    assert not torch.equal(a, LatentCode(3, seed=6).sample((50,)))
    assert torch.equal(LatentCode(3, seed=1).manual_seed(5).sample((50,)), a)
    # Unseeded: follows torch's global generator.
    torch.manual_seed(3)
    b = LatentCode(3).sample((50,))
    torch.manual_seed(3)
    assert torch.equal(b, LatentCode(3).sample((50,)))


# ------------------------------------------------------------------ fixing the code


def test_fix_unfix_and_context_manager():
    latent = LatentCode(3, seed=0)
    env = _env(4, 4, latent=latent)
    with latent.fixed([0.5, 0.5, 0.0]):
        td = env.rollout(8, break_when_any_done=False)
        assert torch.equal(td["latent"], torch.tensor([0.5, 0.5, 0.0]).expand(4, 8, 3))
    assert latent._fixed is None
    # Sampling is back: one-hot codes, not all the same.
    codes = env.rollout(4)["latent"][:, 0]
    assert torch.equal(codes.sum(-1), torch.ones(4)) and not (codes == 0.5).any()
    latent.fix(latent.one_hot(2))
    assert (env.reset()["latent"].argmax(-1) == 2).all()
    # Nested context managers restore the outer fixed code.
    with latent.fixed([1.0, 0.0, 0.0]):
        assert (env.reset()["latent"].argmax(-1) == 0).all()
    assert (env.reset()["latent"].argmax(-1) == 2).all()
    latent.unfix()
    assert latent._fixed is None
    # The context manager restores even on error.
    with pytest.raises(RuntimeError, match="boom"), latent.fixed([0.0, 1.0, 0.0]):
        raise RuntimeError("boom")
    assert latent._fixed is None


def test_fix_per_env_codes():
    latent = LatentCode(3, seed=0)
    env = _env(4, 4, latent=latent)
    codes = torch.eye(3)[[0, 1, 2, 0]]
    with latent.fixed(codes):
        td = env.rollout(8, break_when_any_done=False)
    assert torch.equal(td["latent"], codes[:, None].expand(4, 8, 3))
    # A per-env code that does not fit the batch is refused at reset.
    with latent.fixed(torch.eye(3)), pytest.raises(ValueError, match=r"\(3, 3\)"):
        env.reset()


def test_fixed_code_in_standalone_forward():
    latent = LatentCode(3)
    with latent.fixed([0.25, 0.25, 0.5]):
        td = latent(TensorDict(batch_size=[2, 5]))
    assert torch.equal(td["latent"], torch.tensor([0.25, 0.25, 0.5]).expand(2, 5, 3))


# ------------------------------------------------------------------ partial resets


def test_partial_reset_redraws_only_reset_envs():
    latent = LatentCode(3, seed=0)
    env = TransformedEnv(CirclesEnv(batch_size=6, horizon=50, start_noise=0.1, seed=0), latent)
    td = step_mdp(env.rollout(3)[..., -1])
    mask = torch.tensor([True, False, True, False, True, False])
    old_codes, old_obs = td["latent"].clone(), td["observation"].clone()
    changed = torch.zeros(6, dtype=torch.bool)
    for _ in range(10):
        inp = td.clone()
        inp["_reset"] = mask[:, None]
        out = env.reset(inp)
        assert torch.equal(out["latent"][~mask], old_codes[~mask])
        assert torch.equal(out["observation"][~mask], old_obs[~mask])
        assert torch.equal(out["latent"].sum(-1), torch.ones(6))
        # The reset envs restart from their (noisy) start: five equal history slots.
        start = out["observation"][mask].reshape(-1, 5, 2)
        assert torch.equal(start, start[:, :1].expand_as(start))
        assert not out["done"].any()
        changed |= (out["latent"] != old_codes).any(-1)
    assert changed[mask].all() and not changed[~mask].any()


def test_partial_reset_with_fixed_per_env_codes():
    latent = LatentCode(3, seed=0)
    env = _env(4, 50, latent=latent)
    td = step_mdp(env.rollout(2)[..., -1])
    old = td["latent"].clone()
    td["_reset"] = torch.tensor([[True], [False], [False], [True]])
    with latent.fixed(torch.eye(3)[[2, 2, 2, 1]]):
        out = env.reset(td)
    expected = old.clone()
    expected[0], expected[3] = torch.eye(3)[2], torch.eye(3)[1]
    assert torch.equal(out["latent"], expected)


# ------------------------------------------------------------------ offline use


def test_standalone_forward_on_tensordict():
    latent = LatentCode(4, seed=0)
    td = TensorDict(observation=torch.zeros(50, 7, 10), batch_size=[50, 7])
    out = latent(td)
    assert out is td and td["latent"].shape == (50, 7, 4)
    assert torch.equal(td["latent"].sum(-1), torch.ones(50, 7))
    # One code per element: they vary over the batch.
    assert td["latent"].argmax(-1).unique().numel() == 4


def test_replay_buffer_transform():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), batch_size=64, transform=LatentCode(3, seed=0)
    )
    rb.extend(TensorDict(observation=torch.randn(100, 10), batch_size=[100]))
    batch = rb.sample()
    assert batch["latent"].shape == (64, 3)
    assert torch.equal(batch["latent"].sum(-1), torch.ones(64))
    assert batch["latent"].argmax(-1).unique().numel() == 3
    # The stored data is untouched: codes are drawn at sampling time.
    assert "latent" not in rb.storage[:10].keys()


def test_reset_parent_then_reuse_with_another_batch_size():
    latent = LatentCode(3, seed=0)
    env = _env(4, latent=latent)
    check_env_specs(env)
    latent.reset_parent()
    env2 = _env(7, latent=latent)
    check_env_specs(env2)
    assert env2.observation_spec["latent"].shape == (7, 3)
    assert env2.reset()["latent"].shape == (7, 3)
    latent.reset_parent()
    env3 = _env(1, latent=latent)
    assert env3.rollout(3)["latent"].shape == (1, 3, 3)


# ------------------------------------------------------------------ errors


def test_unknown_prior_error_names_it_and_lists_valid_ones():
    with pytest.raises(ValueError, match="beta") as err:
        LatentCode(3, prior="beta")
    for name in PRIORS:
        assert name in str(err.value)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"probs": [0.5, 0.5]}, "probs must be 3"),
        ({"probs": [0.5, 0.6, -0.1]}, "non-negative"),
        ({"probs": [0.2, 0.2, 0.2]}, "summing to 1"),
        ({"probs": [0.2, 0.3, 0.5], "prior": "gaussian"}, "categorical"),
        ({"prior": "uniform", "low": 1.0, "high": 1.0}, "low < high"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LatentCode(3, **kwargs)
    with pytest.raises(ValueError, match="dim must be >= 1"):
        LatentCode(0)


def test_bad_fixed_codes():
    latent = LatentCode(3)
    with pytest.raises(ValueError, match=r"end in dim 3.*\(2,\)"):
        latent.fix([0.5, 0.5])
    with pytest.raises(ValueError, match=r"end in dim 3"):
        latent.fix(1.0)
    with pytest.raises(ValueError, match=r"\[0.0, 1.0\]"):
        latent.fix([1.5, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        latent.fix([float("nan"), 0.0, 0.0])
    uni = LatentCode(2, prior="uniform", low=-1.0, high=1.0)
    with pytest.raises(ValueError, match=r"\[-1.0, 1.0\]"):
        uni.fix([2.0, 0.0])
    LatentCode(2, prior="gaussian").fix([5.0, -5.0])  # unbounded: any finite code
    assert latent._fixed is None  # failed fixes leave the transform sampling
    with pytest.raises(ValueError, match=r"index must lie in \[0, 2\]"):
        latent.one_hot(3)
    with pytest.raises(ValueError, match="not categorical"):
        uni.one_hot(0)


# ------------------------------------------------------------------ torchrl API it relies on


def test_built_on_documented_transform_hooks_only():
    """LatentCode overrides only Transform's extension points and imports no private torchrl name.

    If a torchrl upgrade renames or drops one of these hooks, this test names it (and the
    behavioural tests above say what broke).
    """
    import ast
    import inspect

    from torchrl.envs.transforms import Transform

    from infogail_trl.transforms import latent_code

    hooks = {"_reset", "_step", "_reset_on_native_autoreset"}
    overridden = {
        name
        for name in vars(LatentCode)
        if name.startswith("_") and not name.startswith("__") and hasattr(Transform, name)
    }
    assert overridden == hooks, f"LatentCode overrides {overridden}, expected only {hooks}"
    for name in (*hooks, "transform_observation_spec", "transform_state_spec", "forward"):
        assert callable(getattr(Transform, name, None)), f"torchrl Transform lost {name!r}"
    params = list(inspect.signature(Transform._reset).parameters)
    assert params == ["self", "tensordict", "tensordict_reset"], params
    params = list(inspect.signature(Transform._step).parameters)
    assert params == ["self", "tensordict", "next_tensordict"], params
    tree = ast.parse(inspect.getsource(latent_code))
    private = [
        f"{node.module}.{alias.name}"
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("torchrl")
        for alias in node.names
        if alias.name.startswith("_") or "._" in (node.module or "")
    ]
    assert not private, f"latent_code imports private torchrl names: {private}"


def test_reset_hook_sees_the_reset_mask_and_the_previous_code():
    """The torchrl behaviour partial resets rely on: ``_reset`` gets the "_reset" mask and the
    previous code (a state key) in its input tensordict."""
    seen = {}

    class Probe(LatentCode):
        def _reset(self, tensordict, tensordict_reset):
            seen["keys"] = set(tensordict.keys())
            return super()._reset(tensordict, tensordict_reset)

    env = _env(3, 50, latent=Probe(3, seed=0))
    td = step_mdp(env.rollout(2)[..., -1])
    td["_reset"] = torch.tensor([[True], [False], [False]])
    env.reset(td)
    assert {"_reset", "latent"} <= seen["keys"]


def test_step_without_a_code_is_named():
    env = _env(2, 4)
    td = env.reset()
    td["action"] = torch.zeros(2, 2)
    with pytest.raises(KeyError, match="LatentCode: the step input lacks the code 'latent'"):
        env.step(td.exclude("latent"))


def test_native_autoreset_hook_redraws_like_reset():
    latent = LatentCode(3, seed=0)
    env = _env(4, 50, latent=latent)
    td = step_mdp(env.rollout(2)[..., -1])
    old = td["latent"].clone()
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    out = latent._reset_on_native_autoreset(td, td.clone())
    assert torch.equal(out["latent"][[1, 3]], old[[1, 3]])
    assert torch.equal(out["latent"].sum(-1), torch.ones(4))

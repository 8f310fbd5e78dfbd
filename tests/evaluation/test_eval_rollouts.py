"""infogail_trl.evaluation.rollouts and .evaluate: per-code rollouts and task-blind metrics."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv

from infogail_trl.envs import CirclesEnv
from infogail_trl.evaluation import (
    CODE_SELECTION_METRICS,
    evaluate_codes,
    find_latent,
    posterior_accuracy,
    rollout_codes,
    trajectory_positions,
)
from infogail_trl.modules import make_policy, make_posterior
from infogail_trl.transforms import LatentCode


def test_rollout_codes_shapes_and_fixed_codes():
    steps, per_code = 16, 2
    latent = LatentCode(3, seed=0)
    calls: list[int] = []

    def factory(n: int) -> TransformedEnv:
        calls.append(n)
        return TransformedEnv(CirclesEnv(batch_size=n, horizon=steps), latent)

    policy = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
    codes = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.0]])
    rng_before = torch.random.get_rng_state()
    td = rollout_codes(
        policy, factory, latent, codes=codes, episodes_per_code=per_code, steps=steps, seed=3
    )
    assert torch.equal(torch.random.get_rng_state(), rng_before)
    assert calls == [6]
    assert td.batch_size == (6, steps)
    assert td["observation"].shape == (6, steps, 10) and td["action"].shape == (6, steps, 2)
    assert td["code_index"].dtype == torch.long
    assert td["code_index"][:, 0].tolist() == [0, 0, 1, 1, 2, 2]
    expected = codes[td["code_index"]]
    assert torch.equal(td["latent"], expected)
    assert torch.equal(td["next", "latent"], expected)
    assert latent._fixed is None  # the code is released after the rollout
    # Deterministic: the two rollouts of a code agree (mean action, no start noise).
    torch.testing.assert_close(td["action"][0], td["action"][1])
    assert not torch.allclose(td["action"][0], td["action"][2])
    assert trajectory_positions(td).shape == (6, steps + 1, 2)


def test_rollout_codes_fresh_latent_and_errors():
    latent = LatentCode(3)
    # A factory that builds its own LatentCode: the env's one is fixed.
    factory = lambda n: TransformedEnv(CirclesEnv(batch_size=n, horizon=8), LatentCode(3))  # noqa: E731
    policy = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
    td = rollout_codes(
        policy,
        factory,
        latent,
        codes=torch.eye(3),
        episodes_per_code=1,
        steps=8,
        deterministic=False,
    )
    assert torch.equal(td["latent"], torch.eye(3)[:, None].expand(3, 8, 3))
    with pytest.raises(ValueError, match=r"\[num_codes, 3\]"):
        rollout_codes(policy, factory, latent, codes=torch.eye(2), episodes_per_code=1, steps=8)
    bare = lambda n: CirclesEnv(batch_size=n, horizon=8)  # noqa: E731
    with pytest.raises(ValueError, match="LatentCode"):
        rollout_codes(policy, bare, latent, codes=torch.eye(3), episodes_per_code=1, steps=8)


def test_find_latent():
    latent = LatentCode(3)
    assert find_latent(TransformedEnv(CirclesEnv(batch_size=2, horizon=4), latent)) is latent
    with pytest.raises(ValueError, match="exactly one LatentCode"):
        find_latent(CirclesEnv(batch_size=2, horizon=4))


def _final_x_metrics(td, code_index, num_codes):
    """A toy task's mode metrics: the sign of the final x position."""
    calls.append((tuple(td.batch_size), code_index.tolist(), num_codes))
    right = td["next", "observation"][:, -1, -2] > 0
    return {"modes_reproduced": int(right.any()), "code_consistency": float(right.double().mean())}


calls: list = []


def test_evaluate_codes_is_task_blind(demos):
    calls.clear()
    latent = LatentCode(3)
    factory = lambda n: TransformedEnv(CirclesEnv(batch_size=n, horizon=8), LatentCode(3))  # noqa: E731
    policy = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
    posterior = make_posterior(observation_dim=10, action_dim=2, latent_dim=3)
    kwargs = dict(
        policy=policy,
        env_factory=factory,
        latent=latent,
        expert=demos,
        episodes_per_code=2,
        steps=8,
        seed=1,
        deterministic=False,
    )
    m = evaluate_codes(posterior=posterior, mode_metrics=_final_x_metrics, **kwargs)
    assert calls == [((6, 8), [0, 0, 1, 1, 2, 2], 3)]
    assert m["posterior_accuracy"] == posterior_accuracy(posterior, demos, num_codes=3)[0]
    assert m["num_codes"] == 3 and m["episodes_per_code"] == 2 and m["deterministic"] is False
    # same seed, same rollouts (sampled actions are seeded too); the rollout can be returned
    again = evaluate_codes(
        posterior=None, mode_metrics=_final_x_metrics, return_rollout=True, **kwargs
    )
    assert again["posterior_accuracy"] is None
    assert again["code_consistency"] == m["code_consistency"]
    assert again["rollout"].batch_size == (6, 8)
    with pytest.raises(KeyError, match="code_consistency"):
        evaluate_codes(
            posterior=None, mode_metrics=lambda td, c, k: {"modes_reproduced": 0}, **kwargs
        )


def test_evaluate_codes_one_code_scores_no_selection(demos):
    # One code (traffic's runs without a latent code): a posterior "recognises" it on every pair
    # and every rollout "follows" the one mode, so the code-selection scores are None, not 1.0.
    calls.clear()
    latent = LatentCode(1)
    factory = lambda n: TransformedEnv(CirclesEnv(batch_size=n, horizon=8), LatentCode(1))  # noqa: E731
    m = evaluate_codes(
        policy=make_policy(observation_dim=10, action_dim=2, latent_dim=1),
        posterior=make_posterior(observation_dim=10, action_dim=2, latent_dim=1),
        env_factory=factory,
        latent=latent,
        expert=demos,
        mode_metrics=lambda td, c, k: {"modes_reproduced": 1, "code_consistency": 1.0, "x": 2},
        episodes_per_code=2,
        steps=8,
    )
    assert {k: m[k] for k in CODE_SELECTION_METRICS} == dict.fromkeys(CODE_SELECTION_METRICS)
    assert m["x"] == 2 and m["num_codes"] == 1

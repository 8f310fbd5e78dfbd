"""Tests of BC pretraining with random codes (infogail_trl/objectives/bc.py)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl.experts import CirclesExpert, collect_circles_demos
from infogail_trl.modules import make_policy
from infogail_trl.objectives import bc_loss, bc_pretrain
from infogail_trl.transforms import LatentCode


@pytest.fixture(scope="module")
def demos() -> TensorDict:
    return collect_circles_demos(episodes_per_mode=4, horizon=64, seed=0)


def _policy(seed: int = 0):
    torch.manual_seed(seed)
    return make_policy(observation_dim=10, action_dim=2, latent_dim=3, hidden=(64, 64))


def _mean_action(policy, observation: torch.Tensor, latent: LatentCode) -> torch.Tensor:
    td = latent(TensorDict(observation=observation, batch_size=observation.shape[:-1]))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(td)["action"]


def test_bc_reduces_loss_and_clones_the_expert(demos):
    policy = _policy()
    flat = demos.reshape(-1)
    latent = LatentCode(3, seed=0)
    before = _mean_action(policy, flat["observation"], latent)
    losses = bc_pretrain(policy, demos, latent, epochs=60, batch_size=256, lr=3e-3)
    assert len(losses) == 60
    assert losses[-1] < 0.15 * losses[0]
    assert all(torch.isfinite(torch.tensor(losses)))
    # The cloned mean action points where the (noise-free) expert heads on training states,
    # whatever code it is given (the codes were random during BC).
    clean = CirclesExpert().direction(flat["observation"][..., -2:], flat["mode"])
    after = _mean_action(policy, flat["observation"], latent)
    cos_after = torch.nn.functional.cosine_similarity(after, clean, dim=-1)
    cos_before = torch.nn.functional.cosine_similarity(before, clean, dim=-1)
    assert cos_after.mean() > 0.95 and (cos_after > 0.8).float().mean() > 0.95
    assert cos_before.mean() < 0.5
    mse = (after - flat["action"]).pow(2).sum(-1).mean()
    assert mse < 0.2  # the expert's own noise is ~0.01
    # bc_loss agrees with the last epoch's reported loss on the same kind of data.
    batch = flat.select("observation", "action").clone()
    latent(batch)
    assert abs(bc_loss(policy, batch).item() - losses[-1]) < 0.05


def test_bc_never_reads_mode(demos):
    class Spy(torch.nn.Module):
        """Records the keys of every tensordict the policy is given."""

        def __init__(self, policy):
            super().__init__()
            self.policy = policy
            self.seen: list[set] = []

        @property
        def in_keys(self):
            return self.policy.in_keys

        def parameters(self, recurse: bool = True):
            return self.policy.parameters(recurse)

        def get_dist(self, td: TensorDictBase):
            self.seen.append(set(td.keys(True, True)))
            return self.policy.get_dist(td)

    spy = Spy(_policy())
    losses = bc_pretrain(spy, demos, LatentCode(3, seed=0), epochs=2, batch_size=128)
    assert spy.seen and len(losses) == 2
    for keys in spy.seen:
        assert "mode" not in keys
        assert "observation" in keys and "latent" in keys
        assert "action" not in keys  # the target is not an input either
    # Without the mode labels, BC runs the same (and gives the same losses).
    no_mode = demos.exclude("mode")
    a = bc_pretrain(_policy(), demos, LatentCode(3, seed=0), epochs=3, batch_size=128)
    b = bc_pretrain(_policy(), no_mode, LatentCode(3, seed=0), epochs=3, batch_size=128)
    assert a == b


def test_bc_codes_are_random_per_sample(demos):
    seen: list[torch.Tensor] = []
    policy = _policy()
    get_dist = policy.get_dist

    def record(td):
        seen.append(td["latent"].clone())
        return get_dist(td)

    policy.get_dist = record
    bc_pretrain(policy, demos, LatentCode(3, seed=0), epochs=1, batch_size=10_000)
    codes = seen[0]
    assert codes.shape == (demos.numel(), 3)
    freq = codes.mean(0)
    torch.testing.assert_close(freq, torch.full((3,), 1 / 3), atol=0.05, rtol=0)
    # Codes are drawn independently of the expert's modes.
    mode = demos.reshape(-1)["mode"]
    for m in range(3):
        torch.testing.assert_close(codes[mode == m].mean(0), freq, atol=0.08, rtol=0)


def test_bc_reproducible(demos):
    a = bc_pretrain(_policy(), demos, LatentCode(3, seed=1), epochs=2, seed=4)
    b = bc_pretrain(_policy(), demos, LatentCode(3, seed=1), epochs=2, seed=4)
    assert a == b


def test_bc_loss_is_mean_squared_error():
    policy = _policy()
    td = TensorDict(
        observation=torch.randn(6, 10),
        latent=torch.eye(3)[[0, 1, 2, 0, 1, 2]],
        action=torch.randn(6, 2),
        batch_size=[6],
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        loc = policy(td.exclude("action"))["loc"]
    expected = (loc - td["action"]).pow(2).sum(-1).mean()
    before = td.clone()
    torch.testing.assert_close(bc_loss(policy, td), expected)
    # The caller's batch is left as it was (no loc/scale written, the target kept).
    assert set(td.keys()) == {"observation", "latent", "action"}
    assert torch.equal(td["action"], before["action"])

"""Tests of the TRPO loss and natural-gradient step (infogail_trl/objectives/trpo.py)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import (
    AddStateIndependentNormalScale,
    NormalParamExtractor,
    TensorDictModule,
)
from torch import nn
from torch.func import functional_call
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

from infogail_trl.objectives.trpo import (
    TRPOLoss,
    conjugate_gradient,
    make_fisher_vector_product,
    trpo_step,
)

OBS_DIM = 3
ACT_DIM = 2
KINDS = ["independent", "tanh", "normal_fixed_scale", "learned_scale"]


def make_actor(kind: str, *, seed: int = 0, hidden: int = 16) -> ProbabilisticActor:
    """A small Gaussian actor of the given kind (all read ``observation``, write ``action``)."""
    torch.manual_seed(seed)
    if kind in ("independent", "tanh", "tanh_loc"):
        net = nn.Sequential(nn.Linear(OBS_DIM, hidden), nn.Tanh(), nn.Linear(hidden, 2 * ACT_DIM))
        net.append(NormalParamExtractor())
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        dist_class = IndependentNormal if kind == "independent" else TanhNormal
        kwargs = {"low": -2.0, "high": 2.0} if kind == "tanh" else {}
        if kind == "tanh_loc":
            kwargs = {"tanh_loc": True, "upscale": 2.0}
        return ProbabilisticActor(
            module,
            in_keys=["loc", "scale"],
            distribution_class=dist_class,
            distribution_kwargs=kwargs,
            return_log_prob=True,
        )
    if kind == "normal_fixed_scale":
        # torch's Normal, per-dimension log-probs, scale given through distribution_kwargs
        net = nn.Sequential(nn.Linear(OBS_DIM, hidden), nn.Tanh(), nn.Linear(hidden, ACT_DIM))
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc"])
        return ProbabilisticActor(
            module,
            in_keys=["loc"],
            distribution_class=torch.distributions.Normal,
            distribution_kwargs={"scale": 0.4},
            return_log_prob=True,
        )
    if kind == "learned_scale":
        net = nn.Sequential(
            nn.Linear(OBS_DIM, hidden),
            nn.Tanh(),
            nn.Linear(hidden, ACT_DIM),
            AddStateIndependentNormalScale(ACT_DIM),
        )
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        return ProbabilisticActor(
            module,
            in_keys=["loc", "scale"],
            distribution_class=IndependentNormal,
            return_log_prob=True,
        )
    raise ValueError(kind)


def collect(actor: ProbabilisticActor, n: int, *, seed: int = 1) -> TensorDict:
    """What a collector stores: observation, loc, scale, action (sampled), action_log_prob."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS_DIM, generator=gen)
    torch.manual_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        return actor(TensorDict({"observation": obs}, [n]))


def target(obs: torch.Tensor) -> torch.Tensor:
    w = torch.tensor([[0.8, -0.5, 0.3], [0.2, 0.6, -0.7]])
    return 0.6 * torch.tanh(obs @ w.T)


def bandit_reward(batch: TensorDict) -> torch.Tensor:
    return -((batch["action"] - target(batch["observation"])) ** 2).sum(-1, keepdim=True)


def with_advantage(actor: ProbabilisticActor, n: int = 256, *, seed: int = 1) -> TensorDict:
    batch = collect(actor, n, seed=seed)
    reward = bandit_reward(batch)
    batch["advantage"] = reward - reward.mean()
    return batch


def flat_params(actor: nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1).clone() for p in actor.parameters()])


# --------------------------------------------------------------------------------------------
# the loss


@pytest.mark.parametrize("kind", KINDS + ["tanh_loc"])
def test_loss_at_behaviour_policy(kind):
    actor = make_actor(kind)
    batch = with_advantage(actor)
    loss = TRPOLoss(actor, normalize_advantage=False)
    out = loss(batch)
    assert set(out.keys()) == {"loss_objective", "kl", "entropy"}
    # ratio == 1 at the behaviour policy: the surrogate is minus the mean advantage, KL is 0
    assert out["loss_objective"].item() == pytest.approx(
        -batch["advantage"].mean().item(), abs=1e-5
    )
    assert out["kl"].item() == pytest.approx(0.0, abs=1e-6)
    assert math.isfinite(out["entropy"].item())
    # loss_objective is differentiable in the actor's parameters
    out["loss_objective"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_normalised_advantage_and_entropy_bonus():
    actor = make_actor("independent")
    batch = with_advantage(actor)
    batch["advantage"] = batch["advantage"] * 7.0 + 3.0
    out = TRPOLoss(actor)(batch)  # normalize_advantage=True by default
    assert out["loss_objective"].item() == pytest.approx(0.0, abs=1e-5)
    loss = TRPOLoss(actor, entropy_coeff=0.1)
    out = loss(batch)
    # IndependentNormal has a closed-form entropy
    expected = torch.log(batch["scale"] * math.sqrt(2 * math.pi * math.e)).sum(-1).mean()
    assert out["entropy"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert out["loss_entropy"].item() == pytest.approx(-0.1 * expected.item(), rel=1e-5)


def test_tanh_entropy_estimate_close_to_monte_carlo():
    actor = make_actor("tanh")
    batch = with_advantage(actor, n=4096)
    out = TRPOLoss(actor)(batch)
    # Monte Carlo from fresh samples of the same policy
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        dist = actor.get_dist(batch.copy())
        _, log_prob = dist.sample_and_log_prob((4,))
    assert out["entropy"].item() == pytest.approx(-log_prob.mean().item(), abs=0.05)


@pytest.mark.parametrize("kind", ["independent", "tanh_loc", "normal_fixed_scale"])
def test_kl_matches_torch_kl_of_the_gaussians(kind):
    actor = make_actor(kind)
    batch = with_advantage(actor)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    out = TRPOLoss(actor)(batch)
    old = actor.build_dist_from_params(batch)
    new = actor.get_dist(batch.copy())
    while not isinstance(old, torch.distributions.Normal):
        old, new = old.base_dist, new.base_dist
    expected = torch.distributions.kl_divergence(old, new).sum(-1).mean()
    assert expected.item() > 1e-4
    assert out["kl"].item() == pytest.approx(expected.item(), rel=1e-4)


def test_masked_positions_are_ignored():
    actor = make_actor("independent")
    batch = with_advantage(actor, n=64)
    mask = torch.zeros(64, 1, dtype=torch.bool)
    mask[:40] = True
    masked = batch.clone()
    # what a padded trajectory holds past its end: garbage advantage, zero distribution params
    masked["advantage"][40:] = float("nan")
    for key in ("loc", "scale", "action", "action_log_prob"):
        masked[key][40:] = 0.0
    masked[("collector", "mask")] = mask
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    loss = TRPOLoss(actor)
    out_masked = loss(masked)
    out_valid = loss(batch[:40])
    for key in ("loss_objective", "kl", "entropy"):
        assert out_masked[key].item() == pytest.approx(out_valid[key].item(), rel=1e-5, abs=1e-7)
    # the step sees only the valid part too: same update as on the valid rows alone
    twin = copy.deepcopy(actor)
    stats = trpo_step(loss, masked, max_kl=0.01)
    twin_stats = trpo_step(TRPOLoss(twin), batch[:40], max_kl=0.01)
    assert stats["accepted"] == 1.0
    for key, value in twin_stats.items():
        assert stats[key] == pytest.approx(value, rel=1e-4, abs=1e-7), key
    assert torch.allclose(flat_params(actor), flat_params(twin), atol=1e-6)


def test_set_keys_renames_inputs():
    actor = make_actor("independent")
    batch = with_advantage(actor)
    batch.rename_key_("advantage", "adv")
    batch.set(("old", "loc"), batch["loc"])
    batch.set(("old", "scale"), batch["scale"])
    del batch["loc"], batch["scale"]
    loss = TRPOLoss(actor)
    loss.set_keys(advantage="adv", loc=("old", "loc"), scale=("old", "scale"))
    assert "adv" in loss.in_keys and ("old", "loc") in loss.in_keys
    out = loss(batch)
    assert out["kl"].item() == pytest.approx(0.0, abs=1e-6)
    stats = trpo_step(loss, batch, max_kl=0.01)
    assert stats["accepted"] == 1.0


# --------------------------------------------------------------------------------------------
# the step


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("max_kl", [0.001, 0.01, 0.05])
def test_step_respects_trust_region_and_improves(kind, max_kl):
    actor = make_actor(kind)
    batch = with_advantage(actor)
    loss = TRPOLoss(actor)
    before = -loss(batch)["loss_objective"].item()
    stats = trpo_step(loss, batch, max_kl=max_kl)
    assert set(stats) >= {"kl", "surrogate_improvement", "step_fraction", "accepted", "grad_norm"}
    assert stats["accepted"] == 1.0
    assert 0 < stats["step_fraction"] <= 1
    assert stats["grad_norm"] > 0
    out = loss(batch)  # KL(stored behaviour policy || updated policy), recomputed
    assert 0 < out["kl"].item() <= max_kl * (1 + 1e-4)
    assert out["kl"].item() == pytest.approx(stats["kl"], rel=1e-3)
    # a step that uses the trust region: not a vanishing one
    assert out["kl"].item() >= 0.05 * max_kl
    after = -out["loss_objective"].item()
    assert after > before
    assert after - before == pytest.approx(stats["surrogate_improvement"], rel=1e-3)


def test_step_does_not_write_grads_and_only_moves_actor():
    actor = make_actor("independent")
    value = nn.Linear(OBS_DIM, 1)
    value_before = [p.detach().clone() for p in value.parameters()]
    batch = with_advantage(actor)
    before = flat_params(actor)
    trpo_step(TRPOLoss(actor), batch)
    assert not torch.equal(before, flat_params(actor))
    assert all(p.grad is None for p in actor.parameters())
    assert all(torch.equal(a, b) for a, b in zip(value_before, value.parameters(), strict=True))


@pytest.mark.parametrize("normalize", [True, False])
def test_zero_advantage_is_rejected_and_params_unchanged(normalize):
    actor = make_actor("independent")
    batch = with_advantage(actor)
    batch["advantage"] = torch.zeros_like(batch["advantage"])
    before = flat_params(actor)
    stats = trpo_step(TRPOLoss(actor, normalize_advantage=normalize), batch)
    assert stats["accepted"] == 0.0
    assert stats["step_fraction"] == 0.0
    assert stats["grad_norm"] == 0.0
    assert torch.equal(before, flat_params(actor))


def test_failed_line_search_restores_params_exactly():
    actor = make_actor("tanh")
    batch = with_advantage(actor)
    before = flat_params(actor)
    ids = [p.data_ptr() for p in actor.parameters()]
    # an improvement ratio no step can reach: every fraction is tried and rejected
    stats = trpo_step(TRPOLoss(actor), batch, accept_ratio=1e6, backtracks=4)
    assert stats["accepted"] == 0.0 and stats["step_fraction"] == 0.0 and stats["kl"] == 0.0
    assert stats["grad_norm"] > 0
    assert torch.equal(before, flat_params(actor))
    assert ids == [p.data_ptr() for p in actor.parameters()]  # updated in place


@pytest.mark.parametrize("kind", ["independent", "tanh"])
def test_trpo_learns_continuous_bandit(kind):
    actor = make_actor(kind, hidden=32)
    loss = TRPOLoss(actor)
    start = bandit_reward(collect(actor, 2048, seed=1000)).mean().item()
    for it in range(20):
        batch = with_advantage(actor, n=512, seed=it)
        stats = trpo_step(loss, batch, max_kl=0.05)
        assert stats["kl"] <= 0.05
    end = bandit_reward(collect(actor, 2048, seed=1000)).mean().item()
    assert end > start + 0.3
    assert end > 0.5 * start  # rewards are negative: the regret at least halves


@pytest.mark.parametrize("kind", ["independent", "tanh"])
def test_fisher_stride_estimates_the_fisher_on_a_subsample(kind):
    actor = make_actor(kind)
    batch = with_advantage(actor, n=512)
    full = copy.deepcopy(actor)
    trpo_step(TRPOLoss(full), batch, max_kl=0.01)
    loss = TRPOLoss(actor)
    before = -loss(batch)["loss_objective"].item()
    stats = trpo_step(loss, batch, max_kl=0.01, fisher_stride=5)
    # another Fisher matrix, another step; still inside the trust region (measured on the whole
    # batch) and improving
    assert not torch.allclose(flat_params(full), flat_params(actor), atol=1e-6)
    assert stats["accepted"] == 1.0
    out = loss(batch)
    assert 0 < out["kl"].item() <= 0.01 * (1 + 1e-4)
    assert -out["loss_objective"].item() > before


def test_fisher_stride_on_a_batch_of_episodes():
    # a [envs, time] batch is flattened before it is strided
    actor = make_actor("independent")
    batch = with_advantage(actor, n=240).reshape(4, 60)
    stats = trpo_step(TRPOLoss(actor), batch, max_kl=0.01, fisher_stride=7)
    assert stats["accepted"] == 1.0 and 0 < stats["kl"] <= 0.01


def test_trpo_with_fisher_stride_learns_continuous_bandit():
    actor = make_actor("independent", hidden=32)
    loss = TRPOLoss(actor)
    start = bandit_reward(collect(actor, 2048, seed=1000)).mean().item()
    for it in range(20):
        trpo_step(loss, with_advantage(actor, n=512, seed=it), max_kl=0.05, fisher_stride=5)
    end = bandit_reward(collect(actor, 2048, seed=1000)).mean().item()
    assert end > 0.5 * start  # rewards are negative: the regret at least halves


# --------------------------------------------------------------------------------------------
# helpers: conjugate gradient, Fisher-vector product


def test_conjugate_gradient_solves_spd_system():
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(12, 12, generator=gen, dtype=torch.float64)
    a = m @ m.T + 0.5 * torch.eye(12, dtype=torch.float64)
    b = torch.randn(12, generator=gen, dtype=torch.float64)
    calls = []

    def matvec(v):
        calls.append(1)
        return a @ v

    x = conjugate_gradient(matvec, b, iters=50, residual_tol=1e-20)
    assert torch.allclose(x, torch.linalg.solve(a, b), atol=1e-8)
    assert len(calls) <= 50
    # exact in n steps for an n x n system (up to round-off)
    small = torch.tensor([[4.0, 1.0], [1.0, 3.0]], dtype=torch.float64)
    rhs = torch.tensor([1.0, 2.0], dtype=torch.float64)
    x2 = conjugate_gradient(lambda v: small @ v, rhs, iters=2)
    assert torch.allclose(x2, torch.linalg.solve(small, rhs), atol=1e-12)
    # fewer iterations: a worse but still improving solution
    r1 = (a @ conjugate_gradient(lambda v: a @ v, b, iters=1) - b).norm()
    r5 = (a @ conjugate_gradient(lambda v: a @ v, b, iters=5) - b).norm()
    assert r5 < r1 < b.norm()
    with pytest.raises(ValueError, match="iters"):
        conjugate_gradient(matvec, b, iters=0)


@pytest.mark.parametrize("kind", ["independent", "tanh_loc"])
def test_fisher_vector_product_matches_explicit_kl_hessian(kind):
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(2, 2), NormalParamExtractor()).double()
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    dist_class = IndependentNormal if kind == "independent" else TanhNormal
    kwargs = {} if kind == "independent" else {"tanh_loc": True, "upscale": 1.5}
    actor = ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        distribution_class=dist_class,
        distribution_kwargs=kwargs,
        return_log_prob=True,
    )
    obs = torch.randn(7, 2, dtype=torch.float64)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        batch = actor(TensorDict({"observation": obs}, [7]))
    batch["advantage"] = torch.randn(7, 1, dtype=torch.float64)

    names = [n for n, _ in net.named_parameters()]
    shapes = [p.shape for p in net.parameters()]
    theta0 = torch.cat([p.detach().reshape(-1) for p in net.parameters()])

    def gaussian(flat):
        params, offset = {}, 0
        for name, shape in zip(names, shapes, strict=True):
            n = math.prod(shape)
            params[name] = flat[offset : offset + n].view(shape)
            offset += n
        loc, scale = functional_call(net, params, (obs,))
        if kind == "tanh_loc":
            loc = torch.tanh(loc / 1.5) * 1.5  # what TanhNormal(tanh_loc=True) does to loc
        return loc, scale

    ref_loc, ref_scale = (t.detach() for t in gaussian(theta0))

    def mean_kl(flat):
        loc, scale = gaussian(flat)
        kl = torch.distributions.kl_divergence(
            torch.distributions.Normal(ref_loc, ref_scale), torch.distributions.Normal(loc, scale)
        )
        return kl.sum(-1).mean()

    hessian = torch.autograd.functional.hessian(mean_kl, theta0)
    loss = TRPOLoss(actor)
    fvp = make_fisher_vector_product(loss, batch)
    fisher = torch.stack([fvp(e) for e in torch.eye(theta0.numel(), dtype=torch.float64)], 1)
    assert torch.allclose(fisher, hessian, atol=1e-10, rtol=1e-8)
    assert torch.allclose(fisher, fisher.T, atol=1e-12)
    assert torch.linalg.eigvalsh(fisher).min() > -1e-10  # PSD
    v = torch.randn(theta0.numel(), dtype=torch.float64)
    damped = make_fisher_vector_product(loss, batch, damping=0.1)
    assert torch.allclose(damped(v), hessian @ v + 0.1 * v, atol=1e-10)
    with pytest.raises(ValueError, match="shape"):
        fvp(torch.ones(3, dtype=torch.float64))


# --------------------------------------------------------------------------------------------
# bad input


def test_missing_advantage_names_the_key():
    actor = make_actor("independent")
    batch = collect(actor, 16)
    loss = TRPOLoss(actor)
    with pytest.raises(KeyError, match="advantage"):
        loss(batch)
    with pytest.raises(KeyError, match="advantage"):
        trpo_step(loss, batch)
    loss.set_keys(advantage="my_adv")
    with pytest.raises(KeyError, match="my_adv"):
        loss(batch)


def test_missing_stored_params_and_bad_shapes_are_named():
    actor = make_actor("independent")
    batch = with_advantage(actor, n=16)
    loss = TRPOLoss(actor)
    with pytest.raises(KeyError, match="scale"):
        loss(batch.exclude("scale"))
    with pytest.raises(KeyError, match="action_log_prob"):
        loss(batch.exclude("action_log_prob"))
    bad = batch.clone()
    bad["advantage"] = torch.zeros(16, 3)
    with pytest.raises(ValueError, match="advantage"):
        loss(bad)


def test_bad_arguments_are_named():
    actor = make_actor("independent")
    batch = with_advantage(actor, n=16)
    loss = TRPOLoss(actor)
    for kwargs, name in (
        ({"max_kl": 0.0}, "max_kl"),
        ({"damping": -1.0}, "damping"),
        ({"cg_iters": 0}, "cg_iters"),
        ({"backtracks": 0}, "backtracks"),
        ({"backtrack_ratio": 1.0}, "backtrack_ratio"),
        ({"accept_ratio": -0.1}, "accept_ratio"),
        ({"fisher_stride": 0}, "fisher_stride"),
    ):
        with pytest.raises(ValueError, match=name):
            trpo_step(loss, batch, **kwargs)
    with pytest.raises(TypeError, match="ProbabilisticTensorDictSequential"):
        TRPOLoss(nn.Linear(3, 2))

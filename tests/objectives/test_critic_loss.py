"""Tests of CriticLoss and check_reward_pair (infogail_trl/objectives/critic_loss.py)."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from infogail_trl.modules import make_critic
from infogail_trl.modules.networks import scale_uint8
from infogail_trl.objectives import CRITIC_LOSSES, CriticLoss, check_reward_pair
from infogail_trl.transforms import CONVENTIONS, CriticReward, critic_reward

OBS, ACT = 10, 2


def _pairs(n: int, shift: float, *, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        observation=shift + 0.3 * torch.randn(n, OBS, generator=g),
        action=shift + 0.3 * torch.randn(n, ACT, generator=g),
        batch_size=[n],
    )


def _batch(n: int = 128, seed: int = 0) -> TensorDict:
    # Expert pairs around +1, generated pairs around -1: separable.
    return TensorDict(generated=_pairs(n, -1.0, seed=seed), expert=_pairs(n, 1.0, seed=seed + 1))


def _loss(loss_type: str = "wgan", **kwargs) -> CriticLoss:
    torch.manual_seed(0)
    critic = make_critic(observation_dim=OBS, action_dim=ACT, hidden=(32, 32))
    return CriticLoss(critic, loss_type=loss_type, **kwargs)


@pytest.mark.parametrize(
    ("loss_type", "optim", "lr"),
    [
        ("wgan", torch.optim.RMSprop, 1e-3),
        ("wgan_gp", torch.optim.Adam, 1e-3),
        ("gan", torch.optim.Adam, 1e-3),
    ],
)
def test_critic_steps_score_generated_above_expert(loss_type, optim, lr):
    loss = _loss(loss_type)
    opt = optim(loss.critic.parameters(), lr=lr)
    if loss_type == "wgan":
        loss.clip_weights()
    first = None
    for step in range(40):
        out = loss(_batch(seed=step))
        if first is None:
            first = out["loss_critic"].item()
        opt.zero_grad()
        out["loss_critic"].backward()
        opt.step()
        if loss_type == "wgan":
            loss.clip_weights()
    test = _batch(seed=1000)
    with torch.no_grad():
        d_gen = loss.score(test["generated"])
        d_exp = loss.score(test["expert"])
        last = loss(test)["loss_critic"].item()
    assert last < first
    # D scores generated pairs high and expert pairs low, on (almost) every pair...
    assert d_gen.mean() > d_exp.mean()
    assert (d_gen.min() > d_exp.max()) or ((d_gen > d_exp.median()).float().mean() > 0.95)
    # ...so every reward valid for this loss prefers expert pairs.
    for convention in CONVENTIONS:
        try:
            check_reward_pair(loss_type, convention)
        except ValueError:
            continue
        reward = CriticReward(loss.critic, convention=convention)
        r = {}
        for name in ("generated", "expert"):
            td = test[name].clone()
            td["next"] = TensorDict(reward=torch.zeros(128, 1), batch_size=[128])
            r[name] = reward(td)["next", "reward"]
        assert r["expert"].mean() > r["generated"].mean()
        assert (r["expert"] > r["generated"].median()).float().mean() > 0.95
    if loss_type == "wgan":
        assert all((p.abs() <= loss.clip_value + 1e-7).all() for p in loss.critic.parameters())


def test_loss_values_and_keys():
    batch = _batch(16)
    for kind in CRITIC_LOSSES:
        loss = _loss(kind)
        d_gen = loss.score(batch["generated"])
        d_exp = loss.score(batch["expert"])
        out = loss(batch)
        assert set(out.keys()) == set(loss.out_keys)
        if kind == "gan":
            expected = (
                torch.nn.functional.softplus(-d_gen).mean()
                + torch.nn.functional.softplus(d_exp).mean()
            )
        else:
            expected = d_exp.mean() - d_gen.mean()
            torch.testing.assert_close(out["wasserstein_estimate"], -expected.detach())
        if kind == "wgan_gp":
            assert out["gradient_penalty"] >= 0
            expected = expected + loss.gp_coef * out["gradient_penalty"]
            torch.testing.assert_close(out["loss_critic"], expected, atol=1e-3, rtol=1e-3)
        else:
            torch.testing.assert_close(out["loss_critic"], expected)
        torch.testing.assert_close(out["critic_generated"], d_gen.mean().detach())
        torch.testing.assert_close(out["critic_expert"], d_exp.mean().detach())
        assert not out["critic_generated"].requires_grad and out["loss_critic"].requires_grad


@pytest.mark.parametrize("kind", ["wgan", "gan"])
def test_gradient_signs(kind):
    """Minimising the critic loss pushes D(generated) up and D(expert) down."""
    # A critic that returns its input: the gradient w.r.t. the input is that w.r.t. the score.
    critic = TensorDictModule(torch.nn.Identity(), in_keys=["score"], out_keys=["critic_score"])
    loss = CriticLoss(critic, loss_type=kind)
    s_gen = torch.randn(8, 1).requires_grad_(True)
    s_exp = torch.randn(8, 1).requires_grad_(True)
    out = loss(
        TensorDict(
            generated=TensorDict(score=s_gen, batch_size=[8]),
            expert=TensorDict(score=s_exp, batch_size=[8]),
        )
    )
    g_gen, g_exp = torch.autograd.grad(out["loss_critic"], [s_gen, s_exp])
    assert (g_gen < 0).all() and (g_exp > 0).all()
    if kind == "wgan":
        torch.testing.assert_close(g_gen, torch.full((8, 1), -1 / 8))
        torch.testing.assert_close(g_exp, torch.full((8, 1), 1 / 8))


def test_weight_clipping_bounds_all_critic_weights():
    loss = _loss("wgan", clip_value=0.02)
    params = list(loss.critic.parameters())
    assert any((p.abs() > 0.02).any() for p in params)
    before = [p.detach().clone() for p in params]
    loss.clip_weights()
    for p, b in zip(params, before, strict=True):
        assert (p.abs() <= 0.02).all()
        torch.testing.assert_close(p, b.clamp(-0.02, 0.02))


# ------------------------------------------------------------------ gradient penalty


def test_gradient_penalty_linear_critic_is_exact():
    # A critic with no hidden layer is linear: its input gradient is its weight everywhere.
    critic = make_critic(observation_dim=OBS, action_dim=ACT, hidden=())
    loss = CriticLoss(critic, loss_type="wgan_gp")
    weight = critic.module.mlp[0].weight
    batch = _batch(16)
    gp = loss.gradient_penalty(batch["generated"], batch["expert"])
    torch.testing.assert_close(gp, (weight.norm() - 1).pow(2))
    with torch.no_grad():
        weight.mul_(1.0 / weight.norm())
    gp = loss.gradient_penalty(batch["generated"], batch["expert"])
    torch.testing.assert_close(gp, torch.tensor(0.0), atol=1e-6, rtol=0)


def test_gradient_penalty_finite_nonnegative_and_differentiable():
    loss = _loss("wgan_gp")
    batch = _batch(64)
    gp = loss.gradient_penalty(batch["generated"], batch["expert"][:40])
    assert torch.isfinite(gp) and gp >= 0
    gp.backward()
    # Every critic weight gets a gradient (the output bias cannot change an input gradient).
    weights = [p for n, p in loss.critic.named_parameters() if n.endswith("weight")]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in weights)
    # Under no_grad (e.g. logging) the penalty is still computed, without a graph.
    with torch.no_grad():
        again = loss.gradient_penalty(batch["generated"], batch["expert"][:40])
    assert torch.isfinite(again) and not again.requires_grad


def test_gradient_penalty_flattens_batches_of_trajectories():
    loss = _loss("wgan_gp")
    gen = _pairs(24, -1.0, seed=0).reshape(4, 6)
    exp = _pairs(24, 1.0, seed=1).reshape(4, 6)
    torch.manual_seed(3)
    nested = loss.gradient_penalty(gen, exp)
    torch.manual_seed(3)
    flat = loss.gradient_penalty(gen.reshape(-1), exp.reshape(-1))
    torch.testing.assert_close(nested, flat)


def test_gradient_penalty_image_inputs():
    kw = {
        "observation_shape": (3, 16, 16),
        "observation_key": "pixels",
        "aux_dim": 4,
        "hidden": (16,),
        "conv_channels": (4, 8),
        "conv_strides": (2, 2),
    }
    loss = CriticLoss(make_critic(action_dim=ACT, **kw), loss_type="wgan_gp")

    def frames(n: int, seed: int) -> TensorDict:
        g = torch.Generator().manual_seed(seed)
        return TensorDict(
            pixels=torch.randint(0, 256, (n, 3, 16, 16), generator=g, dtype=torch.uint8),
            aux=torch.randn(n, 4, generator=g),
            action=torch.randn(n, ACT, generator=g),
            batch_size=[n],
        )

    gen, exp = frames(8, 0), frames(8, 1)
    out = loss(TensorDict(generated=gen, expert=exp))
    assert torch.isfinite(out["gradient_penalty"]) and out["gradient_penalty"] >= 0
    out["loss_critic"].backward()
    conv = loss.critic.module.trunk[0].weight
    assert conv.grad is not None and conv.grad.abs().sum() > 0
    # uint8 frames are interpolated in the space the critic sees: the same penalty as for
    # frames given already scaled to floats.
    scaled_gen, scaled_exp = gen.clone(), exp.clone()
    scaled_gen["pixels"] = scale_uint8(gen["pixels"])
    scaled_exp["pixels"] = scale_uint8(exp["pixels"])
    torch.manual_seed(7)
    gp_uint8 = loss.gradient_penalty(gen, exp)
    torch.manual_seed(7)
    gp_float = loss.gradient_penalty(scaled_gen, scaled_exp)
    torch.testing.assert_close(gp_uint8, gp_float)


def test_gradient_penalty_on_tensordicts_without_a_device():
    loss = _loss("wgan_gp")
    batch = _batch(16)
    assert batch["generated"].device is None
    assert torch.isfinite(loss(batch)["gradient_penalty"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_gradient_penalty_on_cuda_takes_the_inputs_device():
    loss = _loss("wgan_gp").to("cuda")
    batch = _batch(16)
    on_cuda = TensorDict(
        generated=TensorDict({k: v.cuda() for k, v in batch["generated"].items()}, batch_size=[16]),
        expert=TensorDict({k: v.cuda() for k, v in batch["expert"].items()}, batch_size=[16]),
    )
    assert on_cuda["generated"].device is None  # the device comes from the tensors
    out = loss(on_cuda)
    assert out["gradient_penalty"].device.type == "cuda"


# ------------------------------------------------------------------ keys and errors


def test_keys_nested_and_set_keys():
    critic = TensorDictModule(
        torch.nn.Linear(3, 1), in_keys=[("frames", "small")], out_keys=[("d", "score")]
    )
    loss = CriticLoss(critic, loss_type="gan")
    assert loss.tensor_keys.score == ("d", "score")  # taken from the critic
    assert loss.in_keys == [("generated", "frames", "small"), ("expert", "frames", "small")]
    assert loss.out_keys == ["loss_critic", "critic_generated", "critic_expert"]
    loss.set_keys(generated="policy", expert=("demos", "pairs"))
    assert loss.in_keys == [("policy", "frames", "small"), ("demos", "pairs", "frames", "small")]
    sub = TensorDict(frames=TensorDict(small=torch.randn(5, 3), batch_size=[5]), batch_size=[5])
    td = TensorDict(policy=sub, demos=TensorDict(pairs=sub.clone()))
    assert torch.isfinite(loss(td)["loss_critic"])
    with pytest.raises(KeyError, match=r"under 'policy'.*set_keys\(generated"):
        loss(TensorDict(generated=sub, demos=TensorDict(pairs=sub)))
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(critic="x")


def test_errors_name_the_loss_module_key_and_shape():
    loss = _loss("wgan_gp")
    batch = _batch(16)
    with pytest.raises(KeyError, match=r"CriticLoss: the critic .*needs \['action'\].*expert"):
        loss(TensorDict(generated=batch["generated"], expert=batch["expert"].exclude("action")))
    with pytest.raises(KeyError, match=r"expert pairs as a sub-tensordict under 'expert'"):
        loss(TensorDict(generated=batch["generated"]))
    two = TensorDictModule(torch.nn.Linear(OBS, 2), in_keys=["observation"], out_keys=["s"])
    with pytest.raises(
        ValueError,
        match=r"CriticLoss: the critic TensorDictModule\(in_keys=\['observation'\], "
        r"out_keys=\['s'\]\) wrote 's' of shape \(16, 2\); expected \(16, 1\)",
    ):
        CriticLoss(two)(batch)
    with pytest.raises(ValueError, match=r"unknown loss_type 'lsgan'.*wgan_gp"):
        CriticLoss(loss.critic, loss_type="lsgan")
    with pytest.raises(TypeError, match="CriticLoss: the critic must be a TensorDictModule"):
        CriticLoss(torch.nn.Linear(2, 1))


# ------------------------------------------------------------------ loss / reward pairs


def test_check_reward_pair():
    valid = {("wgan", "wgan"), ("wgan_gp", "wgan"), ("gan", "wgan"), ("gan", "gan")}
    valid.add(("gan", "gan_logit"))
    for pair in itertools.product(CRITIC_LOSSES, CONVENTIONS):
        if pair in valid:
            check_reward_pair(*pair)
        else:
            with pytest.raises(ValueError, match=r"not a logit.*Use critic_reward='wgan'"):
                check_reward_pair(*pair)
    with pytest.raises(ValueError, match=r"softplus\(-score\)"):
        check_reward_pair("wgan", "gan")
    with pytest.raises(ValueError, match="unknown critic_loss 'lsgan'"):
        check_reward_pair("lsgan", "wgan")
    with pytest.raises(ValueError, match="unknown critic_reward 'auto'"):
        check_reward_pair("gan", "auto")
    # The one valid cross pair: for a logit critic, -score is the log-odds gan_logit reward.
    score = torch.randn(5, 1)
    assert torch.equal(
        critic_reward(score, convention="wgan"), critic_reward(score, convention="gan_logit")
    )

"""Tests of InfoGAILLoss (infogail_trl/objectives/infogail_loss.py): signs, gradients, errors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from infogail_trl.modules import make_critic, make_posterior
from infogail_trl.modules.networks import scale_uint8
from infogail_trl.objectives import CRITIC_LOSSES, InfoGAILLoss
from infogail_trl.transforms import CriticReward

OBS, ACT, LAT = 10, 2, 3


def _pairs(n: int, shift: float, *, seed: int, latent: bool = True) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        observation=shift + 0.3 * torch.randn(n, OBS, generator=g),
        action=shift + 0.3 * torch.randn(n, ACT, generator=g),
        batch_size=[n],
    )
    if latent:
        td["latent"] = torch.eye(LAT)[torch.randint(LAT, (n,), generator=g)]
    return td


def _loss(critic_loss: str = "wgan", **kwargs) -> InfoGAILLoss:
    torch.manual_seed(0)
    critic = make_critic(observation_dim=OBS, action_dim=ACT, hidden=(32, 32))
    posterior = make_posterior(observation_dim=OBS, action_dim=ACT, latent_dim=LAT, hidden=(32,))
    return InfoGAILLoss(critic, posterior, critic_loss=critic_loss, **kwargs)


def _batch(n: int = 128, seed: int = 0) -> TensorDict:
    # Expert pairs around +1, generated pairs around -1: separable.
    return TensorDict(
        generated=_pairs(n, -1.0, seed=seed), expert=_pairs(n, 1.0, seed=seed + 1, latent=False)
    )


@pytest.mark.parametrize(
    ("critic_loss", "optim", "lr"),
    [
        ("wgan", torch.optim.RMSprop, 1e-3),
        ("wgan_gp", torch.optim.Adam, 1e-3),
        ("gan", torch.optim.Adam, 1e-3),
    ],
)
def test_critic_steps_score_generated_above_expert(critic_loss, optim, lr):
    loss = _loss(critic_loss)
    opt = optim(loss.critic.parameters(), lr=lr)
    if critic_loss == "wgan":
        loss.clip_critic_weights()
    first = None
    for step in range(40):
        batch = _batch(seed=step)
        out = loss.critic_loss(batch["generated"], batch["expert"])
        if first is None:
            first = out["loss_critic"].item()
        opt.zero_grad()
        out["loss_critic"].backward()
        opt.step()
        if critic_loss == "wgan":
            loss.clip_critic_weights()
    test = _batch(seed=1000)
    with torch.no_grad():
        d_gen = loss.score(test["generated"])
        d_exp = loss.score(test["expert"])
        last = loss.critic_loss(test["generated"], test["expert"])["loss_critic"].item()
    assert last < first
    # D scores generated pairs high and expert pairs low, on (almost) every pair...
    assert d_gen.mean() > d_exp.mean()
    assert (d_gen.min() > d_exp.max()) or ((d_gen > d_exp.median()).float().mean() > 0.95)
    # ...so the reward that goes with the loss prefers expert pairs.
    convention = "gan" if critic_loss == "gan" else "wgan"
    reward = CriticReward(loss.critic, convention=convention)
    r = {}
    for name in ("generated", "expert"):
        td = test[name].clone()
        td["next"] = TensorDict(reward=torch.zeros(128, 1), batch_size=[128])
        r[name] = reward(td)["next", "reward"]
    assert r["expert"].mean() > r["generated"].mean()
    assert (r["expert"] > r["generated"].median()).float().mean() > 0.95
    if critic_loss == "wgan":
        assert all((p.abs() <= loss.clip_value + 1e-7).all() for p in loss.critic.parameters())


def test_loss_values_and_gradient_signs():
    batch = _batch(16)
    for kind in CRITIC_LOSSES:
        loss = _loss(kind)
        d_gen = loss.score(batch["generated"])
        d_exp = loss.score(batch["expert"])
        out = loss.critic_loss(batch["generated"], batch["expert"])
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


@pytest.mark.parametrize("kind", ["wgan", "gan"])
def test_gradient_signs(kind):
    """Minimising the critic loss pushes D(generated) up and D(expert) down."""
    # A critic that returns its input: the gradient w.r.t. the input is that w.r.t. the score.
    critic = TensorDictModule(torch.nn.Identity(), in_keys=["score"], out_keys=["critic_score"])
    posterior = make_posterior(observation_dim=OBS, action_dim=ACT, latent_dim=LAT)
    loss = InfoGAILLoss(critic, posterior, critic_loss=kind)
    s_gen = torch.randn(8, 1).requires_grad_(True)
    s_exp = torch.randn(8, 1).requires_grad_(True)
    out = loss.critic_loss(
        TensorDict(score=s_gen, batch_size=[8]), TensorDict(score=s_exp, batch_size=[8])
    )
    g_gen, g_exp = torch.autograd.grad(out["loss_critic"], [s_gen, s_exp])
    assert (g_gen < 0).all() and (g_exp > 0).all()
    if kind == "wgan":
        torch.testing.assert_close(g_gen, torch.full((8, 1), -1 / 8))
        torch.testing.assert_close(g_exp, torch.full((8, 1), 1 / 8))


def test_forward_outputs():
    loss = _loss("wgan_gp", posterior_coef=2.0)
    out = loss(_batch(32))
    assert {
        "loss_critic",
        "loss_posterior",
        "critic_generated",
        "critic_expert",
        "wasserstein_estimate",
        "gradient_penalty",
        "posterior_accuracy",
    } <= set(out.keys())
    assert out["loss_critic"].requires_grad and out["loss_posterior"].requires_grad
    assert not out["critic_generated"].requires_grad
    gen = _batch(32)["generated"]
    log_q = loss.posterior.log_prob(gen)
    torch.testing.assert_close(out["loss_posterior"], -2.0 * log_q.mean())


def test_weight_clipping_bounds_all_critic_weights():
    loss = _loss("wgan", clip_value=0.02)
    params = list(loss.critic.parameters())
    assert any((p.abs() > 0.02).any() for p in params)
    before = [p.detach().clone() for p in params]
    loss.clip_critic_weights()
    for p, b in zip(params, before, strict=True):
        assert (p.abs() <= 0.02).all()
        torch.testing.assert_close(p, b.clamp(-0.02, 0.02))
    # The posterior is not clipped.
    assert any((p.abs() > 0.02).any() for p in loss.posterior.parameters())


def test_gradient_penalty_linear_critic_is_exact():
    # A critic with no hidden layer is linear: its input gradient is its weight everywhere.
    critic = make_critic(observation_dim=OBS, action_dim=ACT, hidden=())
    posterior = make_posterior(observation_dim=OBS, action_dim=ACT, latent_dim=LAT)
    loss = InfoGAILLoss(critic, posterior, critic_loss="wgan_gp")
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
    assert all(p.grad is None for p in loss.posterior.parameters())
    # Under no_grad (e.g. logging) the penalty is still computed, without a graph.
    with torch.no_grad():
        again = loss.gradient_penalty(batch["generated"], batch["expert"][:40])
    assert torch.isfinite(again) and not again.requires_grad


def test_gradient_penalty_flattens_batches_of_trajectories():
    loss = _loss("wgan_gp")
    gen = _pairs(24, -1.0, seed=0).reshape(4, 6)
    exp = _pairs(24, 1.0, seed=1, latent=False).reshape(4, 6)
    torch.manual_seed(3)
    nested = loss.gradient_penalty(gen, exp)
    torch.manual_seed(3)
    flat = loss.gradient_penalty(gen.reshape(-1), exp.reshape(-1))
    torch.testing.assert_close(nested, flat)


def _image_loss() -> InfoGAILLoss:
    kw = {
        "observation_shape": (3, 16, 16),
        "observation_key": "pixels",
        "aux_dim": 4,
        "hidden": (16,),
        "conv_channels": (4, 8),
        "conv_strides": (2, 2),
    }
    torch.manual_seed(0)
    return InfoGAILLoss(
        make_critic(action_dim=ACT, **kw),
        make_posterior(action_dim=ACT, latent_dim=LAT, **kw),
        critic_loss="wgan_gp",
    )


def _image_pairs(n: int, *, seed: int, latent: bool = True) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        pixels=torch.randint(0, 256, (n, 3, 16, 16), generator=g, dtype=torch.uint8),
        aux=torch.randn(n, 4, generator=g),
        action=torch.randn(n, ACT, generator=g),
        batch_size=[n],
    )
    if latent:
        td["latent"] = torch.eye(LAT)[torch.randint(LAT, (n,), generator=g)]
    return td


def test_gradient_penalty_image_inputs():
    loss = _image_loss()
    gen, exp = _image_pairs(8, seed=0), _image_pairs(8, seed=1, latent=False)
    out = loss(TensorDict(generated=gen, expert=exp))
    assert torch.isfinite(out["gradient_penalty"]) and out["gradient_penalty"] >= 0
    (out["loss_critic"] + out["loss_posterior"]).backward()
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


def test_posterior_loss_decreases_and_does_not_touch_critic():
    loss = _loss("wgan")
    opt = torch.optim.Adam(loss.posterior.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)

    def generated(n: int = 128) -> TensorDict:
        # The action reveals the code: Q can learn to recover it.
        code = torch.randint(LAT, (n,), generator=g)
        centres = torch.tensor([[1.0, 0.0], [-1.0, 1.0], [0.0, -1.0]])
        return TensorDict(
            observation=torch.randn(n, OBS, generator=g),
            action=centres[code] + 0.2 * torch.randn(n, ACT, generator=g),
            latent=torch.eye(LAT)[code],
            batch_size=[n],
        )

    critic_before = [p.detach().clone() for p in loss.critic.parameters()]
    losses, accuracy = [], []
    for _ in range(60):
        out = loss.posterior_loss(generated())
        opt.zero_grad()
        out["loss_posterior"].backward()
        assert all(p.grad is None for p in loss.critic.parameters())
        opt.step()
        losses.append(out["loss_posterior"].item())
        accuracy.append(out["posterior_accuracy"].item())
    assert losses[0] > 0.9  # about log 3 at the start
    assert sum(losses[-5:]) / 5 < 0.3 * losses[0]
    assert sum(accuracy[-5:]) / 5 > 0.9
    for p, b in zip(loss.critic.parameters(), critic_before, strict=True):
        assert torch.equal(p, b)
    # And the critic loss does not reach the posterior.
    loss.posterior.zero_grad(set_to_none=True)
    batch = _batch(16)
    loss.critic_loss(batch["generated"], batch["expert"])["loss_critic"].backward()
    assert all(p.grad is None for p in loss.posterior.parameters())


def test_set_keys_renames_sub_tensordicts():
    loss = _loss("gan")
    loss.set_keys(generated="policy_pairs", expert="demo_pairs")
    batch = _batch(16)
    td = TensorDict(policy_pairs=batch["generated"], demo_pairs=batch["expert"])
    out = loss(td)
    assert torch.isfinite(out["loss_critic"]) and torch.isfinite(out["loss_posterior"])
    assert ("demo_pairs", "observation") in loss.in_keys
    assert ("policy_pairs", "latent") in loss.in_keys
    with pytest.raises(KeyError, match=r"under 'policy_pairs'.*set_keys\(generated"):
        loss(batch)


def test_missing_keys_name_the_key():
    loss = _loss("wgan_gp")
    batch = _batch(16)
    with pytest.raises(KeyError, match=r"generated batch lacks \['latent'\]"):
        loss(TensorDict(generated=batch["generated"].exclude("latent"), expert=batch["expert"]))
    with pytest.raises(KeyError, match=r"expert batch lacks \['action'\]"):
        loss(TensorDict(generated=batch["generated"], expert=batch["expert"].exclude("action")))
    with pytest.raises(KeyError, match=r"generated batch lacks \['observation'\]"):
        loss.critic_loss(batch["generated"].exclude("observation"), batch["expert"])
    with pytest.raises(KeyError, match=r"expert pairs as a sub-tensordict under 'expert'"):
        loss(TensorDict(generated=batch["generated"]))


def test_bad_arguments():
    critic = make_critic(observation_dim=OBS, action_dim=ACT)
    posterior = make_posterior(observation_dim=OBS, action_dim=ACT, latent_dim=LAT)
    with pytest.raises(ValueError, match="separate networks"):
        InfoGAILLoss(posterior, posterior)
    with pytest.raises(ValueError, match=r"unknown critic_loss 'lsgan'.*wgan_gp"):
        InfoGAILLoss(critic, posterior, critic_loss="lsgan")

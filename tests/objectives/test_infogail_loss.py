"""Tests of InfoGAILLoss (objectives/infogail_loss.py): the composition of the critic and
posterior losses, its keys and its back-compatible methods. The losses themselves are tested in
test_critic_loss.py and test_posterior_loss.py."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from infogail_trl.modules import make_critic, make_posterior
from infogail_trl.objectives import CRITIC_LOSSES, CriticLoss, InfoGAILLoss, PosteriorLoss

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
    return TensorDict(
        generated=_pairs(n, -1.0, seed=seed), expert=_pairs(n, 1.0, seed=seed + 1, latent=False)
    )


@pytest.mark.parametrize("kind", CRITIC_LOSSES)
def test_forward_is_the_two_losses(kind):
    loss = _loss(kind, posterior_coef=2.0)
    assert isinstance(loss.critic_objective, CriticLoss)
    assert isinstance(loss.posterior_objective, PosteriorLoss)
    batch = _batch(32)
    torch.manual_seed(1)
    out = loss(batch)
    assert set(out.keys()) == set(loss.out_keys)
    assert out["loss_critic"].requires_grad and out["loss_posterior"].requires_grad
    torch.manual_seed(1)
    critic_out = loss.critic_objective(batch)
    posterior_out = loss.posterior_objective(batch["generated"])
    for part in (critic_out, posterior_out):
        for key, value in part.items():
            assert torch.equal(out[key], value), key
    log_q = loss.posterior.log_prob(batch["generated"])
    torch.testing.assert_close(out["loss_posterior"], -2.0 * log_q.mean())


def test_back_compatible_methods_match_the_parts():
    loss = _loss("wgan_gp", clip_value=0.02, gp_coef=5.0)
    batch = _batch(16)
    gen, exp = batch["generated"], batch["expert"]
    torch.manual_seed(2)
    a = loss.critic_loss(gen, exp)
    torch.manual_seed(2)
    b = loss.critic_objective(batch)
    assert all(torch.equal(a[k], b[k]) for k in b.keys())
    p = loss.posterior_loss(gen)
    assert torch.equal(p["loss_posterior"], loss.posterior_objective(gen)["loss_posterior"])
    assert torch.equal(loss.score(gen), loss.critic_objective.score(gen))
    torch.manual_seed(3)
    gp = loss.gradient_penalty(gen, exp)
    torch.manual_seed(3)
    assert torch.equal(gp, loss.critic_objective.gradient_penalty(gen, exp))
    assert (loss.critic_loss_type, loss.clip_value, loss.gp_coef) == ("wgan_gp", 0.02, 5.0)
    assert loss.score_key == "critic_score" and loss.posterior_coef == 1.0
    loss.clip_critic_weights()
    assert all((p.abs() <= 0.02).all() for p in loss.critic.parameters())
    assert any((p.abs() > 0.02).any() for p in loss.posterior.parameters())  # Q is not clipped
    # The networks are registered once (no duplicate parameters through the two parts).
    n_params = sum(1 for _ in loss.critic.parameters()) + sum(
        1 for _ in loss.posterior.parameters()
    )
    assert len(list(loss.parameters())) == n_params


def test_the_losses_do_not_reach_the_other_network():
    loss = _loss("wgan_gp")
    batch = _batch(16)
    loss.critic_loss(batch["generated"], batch["expert"])["loss_critic"].backward()
    assert all(p.grad is None for p in loss.posterior.parameters())
    loss.critic.zero_grad(set_to_none=True)
    loss.posterior_loss(batch["generated"])["loss_posterior"].backward()
    assert all(p.grad is None for p in loss.critic.parameters())


def test_keys_and_set_keys():
    loss = _loss("gan")
    assert loss.in_keys == [
        ("generated", "observation"),
        ("generated", "action"),
        ("expert", "observation"),
        ("expert", "action"),
        ("generated", "latent"),
    ]
    assert loss.out_keys == [
        "loss_critic",
        "critic_generated",
        "critic_expert",
        "loss_posterior",
        "posterior_accuracy",
    ]
    loss.set_keys(generated="policy_pairs", expert="demo_pairs")
    assert loss.critic_objective.tensor_keys.generated == "policy_pairs"
    batch = _batch(16)
    out = loss(TensorDict(policy_pairs=batch["generated"], demo_pairs=batch["expert"]))
    assert torch.isfinite(out["loss_critic"]) and torch.isfinite(out["loss_posterior"])
    assert ("demo_pairs", "observation") in loss.in_keys
    assert ("policy_pairs", "latent") in loss.in_keys
    assert torch.isfinite(loss.critic_loss(batch["generated"], batch["expert"])["loss_critic"])
    with pytest.raises(KeyError, match=r"under 'policy_pairs'.*set_keys\(generated"):
        loss(batch)


def test_missing_keys_name_the_key():
    loss = _loss("wgan_gp")
    batch = _batch(16)
    with pytest.raises(KeyError, match=r"PosteriorLoss: the posterior .*needs \['latent'\]"):
        loss(TensorDict(generated=batch["generated"].exclude("latent"), expert=batch["expert"]))
    with pytest.raises(KeyError, match=r"needs \['action'\], absent from the expert tensordict"):
        loss(TensorDict(generated=batch["generated"], expert=batch["expert"].exclude("action")))
    with pytest.raises(KeyError, match=r"needs \['observation'\], absent from the generated"):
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


def test_posterior_keys_reach_the_posterior_loss():
    critic = make_critic(observation_dim=OBS, action_dim=ACT)
    q = TensorDictModule(
        torch.nn.Linear(OBS, LAT), in_keys=["observation"], out_keys=[("q", "logits")]
    )
    loss = InfoGAILLoss(critic, q, logits_key=("q", "logits"))
    assert loss.posterior_objective.tensor_keys.logits == ("q", "logits")
    out = loss(_batch(8))
    logits = q(_batch(8)["generated"].select("observation"))["q", "logits"]
    expected = -(_batch(8)["generated", "latent"] * logits.log_softmax(-1)).sum(-1).mean()
    torch.testing.assert_close(out["loss_posterior"], expected)

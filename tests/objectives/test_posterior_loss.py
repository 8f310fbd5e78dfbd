"""Tests of PosteriorLoss (infogail_trl/objectives/posterior_loss.py) and its shared scoring."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from infogail_trl.modules import make_posterior
from infogail_trl.objectives import PosteriorLoss
from infogail_trl.transforms import PosteriorReward

OBS, ACT, LAT = 10, 2, 3
CENTRES = torch.tensor([[1.0, 0.0], [-1.0, 1.0], [0.0, -1.0]])


def _generated(n: int = 128, *, seed: int = 0) -> TensorDict:
    # The action reveals the code: Q can learn to recover it.
    g = torch.Generator().manual_seed(seed)
    code = torch.randint(LAT, (n,), generator=g)
    return TensorDict(
        observation=torch.randn(n, OBS, generator=g),
        action=CENTRES[code] + 0.2 * torch.randn(n, ACT, generator=g),
        latent=torch.eye(LAT)[code],
        batch_size=[n],
    )


class _Cat(torch.nn.Module):
    def __init__(self, n_in: int, n_out: int) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(n_in, n_out)

    def forward(self, *xs: torch.Tensor) -> torch.Tensor:
        return self.lin(torch.cat(xs, -1))


def test_posterior_loss_decreases_and_accuracy_rises():
    torch.manual_seed(0)
    loss = PosteriorLoss(
        make_posterior(observation_dim=OBS, action_dim=ACT, latent_dim=LAT, hidden=(32,))
    )
    opt = torch.optim.Adam(loss.posterior.parameters(), lr=3e-3)
    losses, accuracy = [], []
    for step in range(60):
        out = loss(_generated(seed=step))
        assert set(out.keys()) == set(loss.out_keys)
        opt.zero_grad()
        out["loss_posterior"].backward()
        opt.step()
        losses.append(out["loss_posterior"].item())
        accuracy.append(out["posterior_accuracy"].item())
    assert losses[0] > 0.9  # about log 3 at the start
    assert sum(losses[-5:]) / 5 < 0.3 * losses[0]
    assert sum(accuracy[-5:]) / 5 > 0.9


def test_value_is_minus_coef_mean_log_q_and_matches_the_reward():
    posterior = make_posterior(observation_dim=OBS, action_dim=ACT, latent_dim=LAT)
    gen = _generated(32).reshape(4, 8)
    out = PosteriorLoss(posterior, coef=2.0)(gen)
    log_q = posterior.log_prob(gen)
    torch.testing.assert_close(out["loss_posterior"], -2.0 * log_q.mean())
    hit = posterior.predict(gen) == gen["latent"].argmax(-1)
    torch.testing.assert_close(out["posterior_accuracy"], hit.float().mean())
    # The reward scores the pairs with the same function: reward term = log Q per pair.
    td = gen.clone().set("next", TensorDict(reward=torch.zeros(4, 8, 1), batch_size=[4, 8]))
    reward = PosteriorReward(posterior, coef=1.0)(td)["next", "reward"]
    torch.testing.assert_close(-reward.mean(), PosteriorLoss(posterior)(gen)["loss_posterior"])
    # The input is not written to.
    assert "posterior_logits" not in gen.keys()


def test_continuous_codes_use_the_log_prob_the_posterior_writes():
    posterior = make_posterior(observation_dim=OBS, action_dim=ACT, latent_dim=2, discrete=False)
    loss = PosteriorLoss(posterior)
    assert loss.tensor_keys.log_prob == "posterior_log_prob"
    assert loss.out_keys == ["loss_posterior"]
    gen = _generated(16).exclude("latent").set("latent", torch.randn(16, 2))
    out = loss(gen)
    assert "posterior_accuracy" not in out.keys()
    with torch.no_grad():
        q = posterior(gen.select("observation", "action"))
    dist = torch.distributions.Normal(q["posterior_loc"], q["posterior_scale"])
    torch.testing.assert_close(
        out["loss_posterior"], -dist.log_prob(gen["latent"]).sum(-1).mean(), rtol=1e-5, atol=1e-5
    )


def test_any_module_with_logits_or_log_prob():
    torch.manual_seed(0)
    gen = _generated(16)
    q = TensorDictModule(_Cat(OBS + ACT, LAT), in_keys=["observation", "action"], out_keys=["z"])
    out = PosteriorLoss(q, logits_key="z")(gen)
    logits = q(gen.select("observation", "action"))["z"]
    expected = -(gen["latent"] * logits.log_softmax(-1)).sum(-1).mean()
    torch.testing.assert_close(out["loss_posterior"], expected)
    out["loss_posterior"].backward()
    assert q.module.lin.weight.grad is not None

    # A module that reads the code and writes log Q(c | s, a) ([..., 1] is accepted).
    class Scored(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.inner = _Cat(OBS + ACT, LAT)

        def forward(self, observation, action, code):
            logits = self.inner(observation, action)
            return (code * logits.log_softmax(-1)).sum(-1, keepdim=True)

    scored = TensorDictModule(
        Scored(), in_keys=["observation", "action", ("c", "code")], out_keys=["lq"]
    )
    scored.module.inner.load_state_dict(q.module.state_dict())
    nested = gen.clone().set(("c", "code"), gen["latent"])
    loss = PosteriorLoss(scored, latent_key=("c", "code"), log_prob_key="lq")
    assert loss.in_keys == ["observation", "action", ("c", "code")]
    torch.testing.assert_close(loss(nested)["loss_posterior"], expected)


def test_set_keys_switches_and_renames():
    torch.manual_seed(0)
    q = TensorDictModule(
        _Cat(OBS + ACT, LAT), in_keys=["observation", "action"], out_keys=["logits"]
    )
    loss = PosteriorLoss(q, logits_key="logits")
    loss.set_keys(latent="code")
    assert loss.in_keys == ["observation", "action", "code"]
    gen = _generated(8).rename_key_("latent", "code")
    assert torch.isfinite(loss(gen)["loss_posterior"])
    loss.set_keys(log_prob="other")  # a key this module does not write: caught on the call
    assert loss.out_keys == ["loss_posterior"]
    with pytest.raises(KeyError, match=r"PosteriorLoss: the posterior .*did not write 'other'"):
        loss(gen)
    loss.set_keys(log_prob=None)  # back to the logits
    assert loss.out_keys == ["loss_posterior", "posterior_accuracy"]


def test_errors_name_the_loss_module_key_and_shape():
    four = TensorDictModule(_Cat(OBS + ACT, 4), in_keys=["observation", "action"], out_keys=["z"])
    gen = _generated(8)
    with pytest.raises(
        ValueError,
        match=r"PosteriorLoss: the posterior TensorDictModule\(in_keys=\['observation', "
        r"'action'\], out_keys=\['z'\]\) wrote 'z' of shape \(8, 4\); expected \(8, 3\): one "
        r"logit per dim of the code 'latent'",
    ):
        PosteriorLoss(four, logits_key="z")(gen)
    with pytest.raises(KeyError, match=r"PosteriorLoss: the posterior .*needs \['latent'\]"):
        PosteriorLoss(four, logits_key="z")(gen.exclude("latent"))
    bad = TensorDictModule(_Cat(OBS + ACT, 2), in_keys=["observation", "action"], out_keys=["lq"])
    with pytest.raises(ValueError, match=r"wrote 'lq' of shape \(8, 2\); expected \(8,\)"):
        PosteriorLoss(bad, log_prob_key="lq")(gen)
    with pytest.raises(ValueError, match=r"PosteriorLoss: .*does not write 'posterior_logits'"):
        PosteriorLoss(four)
    with pytest.raises(ValueError, match="not both"):
        PosteriorLoss(four, logits_key="z", log_prob_key="z")
    with pytest.raises(TypeError, match="PosteriorLoss: the posterior must be a TensorDictModule"):
        PosteriorLoss(torch.nn.Linear(2, 2))

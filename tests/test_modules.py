"""Tests of the network builders (infogail_trl/modules)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl.modules import (
    GaussianPolicyNet,
    Posterior,
    StateBody,
    make_critic,
    make_policy,
    make_posterior,
    make_value,
)
from infogail_trl.modules.networks import activation_class, scale_uint8

B, OBS, ACT, LAT, AUX = 5, 10, 2, 3, 4
IMAGE = (3, 24, 24)
SMALL = {"hidden": (16,), "conv_channels": (4, 8), "conv_strides": (2, 2)}


def _vector_td(*batch: int) -> TensorDict:
    return TensorDict(
        observation=torch.randn(*batch, OBS),
        action=torch.randn(*batch, ACT),
        latent=torch.eye(LAT)[torch.randint(LAT, batch)],
        batch_size=list(batch),
    )


def _image_td(*batch: int, dtype: torch.dtype = torch.uint8) -> TensorDict:
    pixels = torch.randint(0, 256, (*batch, *IMAGE), dtype=torch.uint8)
    if dtype != torch.uint8:
        pixels = pixels.to(dtype) / 255.0
    return TensorDict(
        pixels=pixels,
        aux=torch.randn(*batch, AUX),
        action=torch.randn(*batch, ACT),
        latent=torch.eye(LAT)[torch.randint(LAT, batch)],
        batch_size=list(batch),
    )


def _builders(kind: str):
    """The four networks for vector or image+aux inputs."""
    if kind == "vector":
        kw = {"observation_dim": OBS, "hidden": (16,)}
    else:
        kw = {"observation_shape": IMAGE, "observation_key": "pixels", "aux_dim": AUX, **SMALL}
    return {
        "policy": make_policy(action_dim=ACT, latent_dim=LAT, **kw),
        "critic": make_critic(action_dim=ACT, **kw),
        "posterior": make_posterior(action_dim=ACT, latent_dim=LAT, **kw),
        "value": make_value(latent_dim=LAT, **kw),
    }


@pytest.mark.parametrize("kind", ["vector", "image"])
@pytest.mark.parametrize("batch", [(B,), (2, 3)])
def test_shapes(kind, batch):
    nets = _builders(kind)
    td = _vector_td(*batch) if kind == "vector" else _image_td(*batch)
    out = nets["policy"](td.clone())
    assert out["action"].shape == (*batch, ACT)
    assert out["loc"].shape == out["scale"].shape == (*batch, ACT)
    assert out["action_log_prob"].shape == batch
    assert nets["critic"](td.clone())["critic_score"].shape == (*batch, 1)
    assert nets["posterior"](td.clone())["posterior_logits"].shape == (*batch, LAT)
    assert nets["posterior"].log_prob(td).shape == batch
    assert nets["posterior"].predict(td).shape == batch
    assert nets["value"](td.clone())["state_value"].shape == (*batch, 1)


@pytest.mark.parametrize("kind", ["vector", "image"])
def test_in_keys_follow_the_paper_layout(kind):
    nets = _builders(kind)
    state = ["observation"] if kind == "vector" else ["pixels", "aux"]
    assert list(nets["critic"].in_keys) == [*state, "action"]
    assert list(nets["posterior"].in_keys) == [*state, "action"]
    assert list(nets["value"].in_keys) == [*state, "latent"]
    assert set(nets["policy"].in_keys) == {*state, "latent"}
    # D and Q never read the code; nobody reads the expert's mode label.
    for net in nets.values():
        assert "mode" not in net.in_keys
    assert "latent" not in nets["critic"].in_keys


def test_image_inputs_uint8_scaled_like_floats():
    critic = _builders("image")["critic"]
    td = _image_td(B)
    as_float = td.clone()
    as_float["pixels"] = scale_uint8(td["pixels"])
    torch.testing.assert_close(critic(td.clone())["critic_score"], critic(as_float)["critic_score"])
    assert scale_uint8(torch.tensor([0, 128, 255], dtype=torch.uint8)).tolist() == [
        -1.0,
        0.0,
        127 / 128,
    ]


def test_each_input_matters():
    """The outputs depend on the state, aux, code and action they are built to read."""
    nets = _builders("image")
    td = _image_td(B)
    for name, keys in [
        ("critic", ["pixels", "aux", "action"]),
        ("posterior", ["pixels", "aux", "action"]),
        ("value", ["pixels", "aux", "latent"]),
    ]:
        out_key = nets[name].out_keys[0]
        ref = nets[name](td.clone())[out_key]
        for k in keys:
            changed = td.clone()
            changed[k] = 255 - td[k] if td[k].dtype == torch.uint8 else td[k].roll(1, dims=0) + 1.0
            assert not torch.allclose(nets[name](changed)[out_key], ref), (name, k)
    pi = nets["policy"]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        ref = pi(td.clone())["action"]
        other = td.clone()
        other["latent"] = td["latent"].roll(1, dims=-1)
        assert not torch.allclose(pi(other)["action"], ref)


def test_policy_std_fixed_or_learned():
    fixed = make_policy(observation_dim=OBS, action_dim=ACT, latent_dim=LAT, log_std=-1.5)
    names = [n for n, _ in fixed.named_parameters()]
    assert not any("log_std" in n for n in names)
    assert any("log_std" in n for n, _ in fixed.named_buffers())
    td = fixed(_vector_td(B))
    torch.testing.assert_close(td["scale"], torch.full((B, ACT), torch.tensor(-1.5).exp().item()))
    learned = make_policy(
        observation_dim=OBS, action_dim=ACT, latent_dim=LAT, log_std=[-1.0, -2.0], learn_std=True
    )
    params = dict(learned.named_parameters())
    log_std = next(p for n, p in params.items() if "log_std" in n)
    assert log_std.requires_grad and log_std.shape == (ACT,)
    td = learned(_vector_td(B))
    torch.testing.assert_close(td["scale"][0], torch.tensor([-1.0, -2.0]).exp())
    # The log-likelihood's gradient reaches the learned std.
    learned.get_dist(_vector_td(B)).log_prob(torch.zeros(B, ACT)).sum().backward()
    assert log_std.grad is not None and log_std.grad.abs().sum() > 0
    net = GaussianPolicyNet(
        StateBody(state_shape=(4,), out_dim=3), action_dim=3, log_std=0.0, learn_std=False
    )
    assert len(list(net.parameters())) == len(list(net.body.parameters()))


@pytest.mark.parametrize(("low", "high"), [(-1.0, 1.0), (-0.5, 0.25), (2.0, 3.0)])
def test_bounded_policy_actions_within_bounds(low, high):
    pi = make_policy(
        observation_dim=OBS,
        action_dim=ACT,
        latent_dim=LAT,
        bounded=True,
        low=low,
        high=high,
        log_std=1.0,
    )
    td = _vector_td(2000)
    td["observation"] = 10 * td["observation"]
    with set_exploration_type(ExplorationType.RANDOM):
        a = pi(td.clone())["action"]
    assert (a >= low).all() and (a <= high).all()
    # The bounds are used, not just respected: samples spread over most of the interval.
    span = high - low
    assert a.min() < low + 0.1 * span and a.max() > high - 0.1 * span
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        m = pi(td.clone())["action"]
    assert (m >= low).all() and (m <= high).all()
    unbounded = make_policy(observation_dim=OBS, action_dim=ACT, latent_dim=LAT, log_std=1.0)
    with set_exploration_type(ExplorationType.RANDOM):
        assert unbounded(td.clone())["action"].abs().max() > 1.0


def test_deterministic_vs_random_exploration():
    pi = make_policy(observation_dim=OBS, action_dim=ACT, latent_dim=LAT, log_std=-1.0)
    td = _vector_td(4000)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = pi(td.clone())
        again = pi(td.clone())
    assert torch.equal(det["action"], det["loc"])
    assert torch.equal(det["action"], again["action"])
    with set_exploration_type(ExplorationType.RANDOM):
        rnd = pi(td.clone())
    noise = rnd["action"] - rnd["loc"]
    torch.testing.assert_close(rnd["loc"], det["loc"])
    torch.testing.assert_close(
        noise.std(0), torch.full((ACT,), torch.tensor(-1.0).exp().item()), atol=0.02, rtol=0
    )
    torch.testing.assert_close(noise.mean(0), torch.zeros(ACT), atol=0.02, rtol=0)
    # The stored log-prob is that of the sampled action.
    expected = torch.distributions.Normal(rnd["loc"], rnd["scale"]).log_prob(rnd["action"]).sum(-1)
    torch.testing.assert_close(rnd["action_log_prob"], expected)


def test_posterior_discrete_log_prob_and_predict():
    q = make_posterior(observation_dim=OBS, action_dim=ACT, latent_dim=LAT, hidden=(16,))
    assert isinstance(q, Posterior) and q.discrete
    td = _vector_td(B)
    logits = q(td.clone())["posterior_logits"]
    expected = logits.log_softmax(-1).gather(-1, td["latent"].argmax(-1, keepdim=True))[..., 0]
    torch.testing.assert_close(q.log_prob(td), expected)
    all_codes = torch.stack([q.log_prob(td, torch.eye(LAT)[i].expand(B, LAT)) for i in range(LAT)])
    torch.testing.assert_close(all_codes.exp().sum(0), torch.ones(B))
    assert torch.equal(q.predict(td), all_codes.argmax(0))
    # log_prob does not write into the caller's tensordict.
    assert "posterior_logits" not in td.keys()


def test_posterior_continuous_matches_normal():
    q = make_posterior(
        observation_dim=OBS, action_dim=ACT, latent_dim=2, discrete=False, hidden=(16,)
    )
    td = _vector_td(B)
    td["latent"] = torch.randn(B, 2)
    out = q(td.clone())
    assert out["posterior_loc"].shape == out["posterior_scale"].shape == (B, 2)
    assert (out["posterior_scale"] > 0).all()
    ref = torch.distributions.Normal(out["posterior_loc"], out["posterior_scale"])
    torch.testing.assert_close(q.log_prob(td), ref.log_prob(td["latent"]).sum(-1))
    with pytest.raises(ValueError, match="only defined for discrete"):
        q.predict(td)


def test_posterior_and_critic_are_separate_networks():
    critic = make_critic(observation_dim=OBS, action_dim=ACT)
    q = make_posterior(observation_dim=OBS, action_dim=ACT, latent_dim=LAT)
    critic_params = {id(p) for p in critic.parameters()}
    assert not critic_params & {id(p) for p in q.parameters()}


def test_bad_shapes_name_the_shape():
    nets = _builders("image")
    td = _image_td(B)
    small = td.clone()
    small["pixels"] = torch.zeros(B, 3, 20, 20, dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"3, 24, 24.*\(5, 3, 20, 20\)"):
        nets["critic"](small)
    bad_aux = td.clone()
    bad_aux["aux"] = torch.zeros(B, AUX + 1)
    with pytest.raises(ValueError, match=r"must end in dim 4, got \(5, 5\)"):
        nets["value"](bad_aux)
    v = _builders("vector")
    td = _vector_td(B)
    wrong_obs = td.clone()
    wrong_obs["observation"] = torch.zeros(B, OBS - 1)
    with pytest.raises(ValueError, match=r"\[\.\.\., 10\], got \(5, 9\)"):
        v["posterior"](wrong_obs)
    wrong_act = td.clone()
    wrong_act["action"] = torch.zeros(B, 3)
    with pytest.raises(ValueError, match=r"must end in dim 2, got \(5, 3\)"):
        v["critic"](wrong_act)
    with pytest.raises(ValueError, match=r"'latent' must end in dim 3, got \(5, 2\)"):
        v["posterior"].log_prob(td, torch.zeros(B, 2))
    with pytest.raises(KeyError, match="missing input keys"):
        v["posterior"](td.exclude("action"))


def test_bad_builder_arguments():
    with pytest.raises(ValueError, match="exactly one of observation_dim"):
        make_critic(action_dim=ACT)
    with pytest.raises(ValueError, match="exactly one of observation_dim"):
        make_value(observation_dim=OBS, observation_shape=IMAGE, latent_dim=LAT)
    with pytest.raises(ValueError, match=r"\(d,\) or \(C, H, W\), got \(3, 4\)"):
        make_policy(observation_shape=(3, 4), action_dim=ACT, latent_dim=LAT)
    with pytest.raises(ValueError, match="unknown activation 'swish'"):
        make_critic(observation_dim=OBS, action_dim=ACT, activation="swish")
    with pytest.raises(ValueError, match="same length"):
        StateBody(state_shape=IMAGE, out_dim=1, conv_channels=(4, 8), conv_strides=(2,))
    with pytest.raises(ValueError, match="expected 1 extra inputs, got 0"):
        StateBody(state_shape=(4,), extra_dims=(2,), out_dim=1)(torch.zeros(3, 4))
    assert activation_class("relu") is torch.nn.ReLU

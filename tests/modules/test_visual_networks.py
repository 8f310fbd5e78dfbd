"""The authors' visual networks (configs/model/visual.yaml) and the unchanged circles networks."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl.experiment import build_networks, compose_config
from infogail_trl.modules import (
    AdditiveCodeBody,
    AuxSubset,
    InputSubset,
    StandardizedVectors,
    StateBody,
    conv_trunk,
    fit_critic_inputs,
    init_head_,
    make_policy,
    make_value,
)
from infogail_trl.modules.networks import body_class, scale_uint8
from infogail_trl.tasks import TaskInputs
from infogail_trl.transforms.resnet_features import ResNetFeatures

AUX, LAT, ACT = 6, 2, 2
FEATURES = (1024, 7, 13)  # ResNet-50 layer3 of the 110x200 frame (the authors' map)
SMALL_FRAME = (3, 50, 50)

#: configs/config.yaml's inline `model:` section before configs/model/ existed: what a run
#: folder's config.yaml of that time holds (a resumed run must compare equal to it).
MODEL_BEFORE = {
    "hidden": [128, 128],
    "critic_hidden": [128, 128],
    "posterior_hidden": [128, 128],
    "activation": "tanh",
    "critic_activation": "leaky_relu",
    "posterior_activation": "tanh",
    "log_std": -2.0,
    "learn_std": False,
    "bounded": False,
}


def _compose(*overrides: str):
    return compose_config("experiment=circles", "data_root=.", *overrides)


def _driving_task(feature_shape=FEATURES) -> SimpleNamespace:
    """What build_networks reads of a driving task: its inputs."""
    return SimpleNamespace(
        inputs=TaskInputs(
            action_dim=ACT,
            observation_shape=feature_shape,
            observation_key="features",
            aux_dim=AUX,
            critic_observation_key="pixels_small",
            critic_observation_shape=SMALL_FRAME,
        )
    )


def _visual_nets(feature_shape=FEATURES):
    cfg = _compose("model=visual", f"latent.dim={LAT}")
    return build_networks(cfg, task=_driving_task(feature_shape))


def _driving_td(n: int, feature_shape=FEATURES) -> TensorDict:
    return TensorDict(
        features=torch.randn(n, *feature_shape),
        pixels_small=torch.randint(0, 256, (n, *SMALL_FRAME), dtype=torch.uint8),
        aux=torch.randn(n, AUX),
        action=torch.rand(n, ACT) * 2 - 1,
        latent=torch.eye(LAT)[torch.arange(n) % LAT],
        batch_size=[n],
    )


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_authors_layout_parameter_counts_on_the_resnet50_map():
    nets = _visual_nets()
    conv_pi = (1024 * 9 + 1) * 256 + (256 * 9 + 1) * 256  # conv 256 3x3, conv 256 3x3 stride 2
    flat_pi = 256 * 2 * 5  # 7x13 -> 5x11 -> 2x5
    dense_pi = (flat_pi + AUX + 1) * 256 + (256 + 1) * 128  # concat aux, dense 256, dense 128
    policy = conv_pi + dense_pi + (LAT + 1) * 128 + (128 + 1) * ACT  # + code's dense 128, head
    value = conv_pi + (flat_pi + AUX + LAT + 1) * 256 + (256 + 1) * 128 + 128 + 1
    conv_d = (27 + 1) * 32 + (32 * 9 + 1) * 64 + (64 * 9 + 1) * 128  # 50 -> 24 -> 11 -> 5
    dense_d = (128 * 5 * 5 + AUX + ACT + 1) * 256 + (256 + 1) * 128
    assert (_count(nets.policy), _count(nets.value)) == (policy, value) == (3_640_322, 3_640_321)
    assert _count(nets.critic) == conv_d + dense_d + 128 + 1 == 947_777
    assert _count(nets.posterior) == conv_d + dense_d + (128 + 1) * LAT == 947_906
    body = nets.policy.module[0].module.body
    assert isinstance(body, AdditiveCodeBody)
    assert body.mlp[0].in_features == flat_pi + AUX  # the code is not concatenated
    assert body.code.in_features == LAT and body.code.out_features == 128
    assert isinstance(nets.value.module, StateBody)  # the authors' baseline concatenates it
    assert nets.value.module.mlp[0].in_features == flat_pi + AUX + LAT
    for net in (nets.policy, nets.value):
        slopes = {m.negative_slope for m in net.modules() if isinstance(m, nn.LeakyReLU)}
        assert slopes == {0.3}  # Keras' LeakyReLU()


def test_visual_shapes_and_keys():
    shape = (64, 7, 13)
    nets = _visual_nets(shape)
    td = _driving_td(5, shape)
    assert set(nets.policy.in_keys) == {"features", "aux", "latent"}
    assert list(nets.critic.in_keys) == ["pixels_small", "aux", "action"]
    assert list(nets.posterior.in_keys) == ["pixels_small", "aux", "action"]
    assert list(nets.value.in_keys) == ["features", "aux", "latent"]
    with set_exploration_type(ExplorationType.RANDOM):
        out = nets.policy(td.clone())
    assert out["action"].shape == (5, ACT) and out["action_log_prob"].shape == (5,)
    assert out["action"].abs().max() <= 1.0  # bounded: a TanhNormal in [-1, 1]
    torch.testing.assert_close(out["scale"][0], torch.tensor([-2.8, -2.5]).exp())
    assert nets.value(td.clone())["state_value"].shape == (5, 1)
    assert nets.critic(td.clone())["critic_score"].shape == (5, 1)
    logits = nets.posterior(td.clone())["posterior_logits"]
    assert logits.shape == (5, LAT)
    expected = logits.log_softmax(-1).gather(-1, td["latent"].argmax(-1, keepdim=True))[:, 0]
    torch.testing.assert_close(nets.posterior.log_prob(td), expected)
    # head_init_std=1e-4: the first actions are (nearly) the squashed zero
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert nets.policy(td.clone())["action"].abs().max() < 1e-2


def test_the_code_is_added_through_its_own_dense_layer():
    body = AdditiveCodeBody(
        state_shape=(16, 7, 13),
        extra_dims=(AUX, LAT),
        out_dim=ACT,
        hidden=(32, 24),
        conv_channels=(8, 8),
        conv_strides=(1, 2),
    )
    state, aux = torch.randn(4, 16, 7, 13), torch.randn(4, AUX)
    c0, c1 = torch.eye(LAT)[[0] * 4], torch.eye(LAT)[[1] * 4]
    assert not torch.allclose(body(state, aux, c0), body(state, aux, c1))
    seen = []
    handle = body.activation.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    body(state, aux, c0), body(state, aux, c1)
    handle.remove()
    # the pre-activations differ by exactly the code layer's map of c1 - c0: a sum, not a concat
    expected = (c1 - c0) @ body.code.weight.T
    torch.testing.assert_close(seen[1] - seen[0], expected, rtol=1e-5, atol=1e-5)
    assert seen[0].shape == (4, 24)
    # with the code's layer at zero, the code no longer matters: no other path carries it
    with torch.no_grad():
        body.code.weight.zero_()
    torch.testing.assert_close(body(state, aux, c0), body(state, aux, c1))
    # the state and aux still do
    assert not torch.allclose(body(state, aux, c0), body(state, aux + 1, c0))
    assert not torch.allclose(body(state, aux, c0), body(state + 1, aux, c0))


def test_uint8_frames_are_scaled_like_floats():
    nets = _visual_nets((64, 7, 13))
    td = _driving_td(3, (64, 7, 13))
    as_float = td.clone()
    as_float["pixels_small"] = scale_uint8(td["pixels_small"])
    for net, key in ((nets.critic, "critic_score"), (nets.posterior, "posterior_logits")):
        torch.testing.assert_close(net(td.clone())[key], net(as_float)[key])
    as_float["pixels_small"] = td["pixels_small"].float()  # unscaled: different
    assert not torch.allclose(
        nets.critic(td.clone())["critic_score"], nets.critic(as_float)["critic_score"]
    )


def test_gradients_never_reach_the_frozen_trunk():
    trunk = ResNetFeatures(arch="resnet18", layer="layer2", weights=None, resize=(55, 100))
    shape = tuple(trunk.feature_shape((3, 110, 200)))
    nets = _visual_nets(shape)
    td = _driving_td(4, shape).exclude("features")
    td["pixels"] = torch.randint(0, 256, (4, 3, 110, 200), dtype=torch.uint8)
    td = trunk(td)
    assert td["features"].shape == (4, *shape) and not td["features"].requires_grad
    nets.policy.get_dist(td).log_prob(td["action"].clamp(-0.9, 0.9)).sum().backward()
    nets.value(td)["state_value"].sum().backward()
    assert all(p.grad is None and not p.requires_grad for p in trunk.parameters())
    for net in (nets.policy, nets.value):
        grads = [p.grad for p in net.parameters()]
        assert all(g is not None for g in grads) and all(g.abs().sum() > 0 for g in grads)
    # the fixed std is a buffer: TRPO never moves it
    assert not any("log_std" in n for n, _ in nets.policy.named_parameters())


def _circles_reference(seed: int) -> dict[str, nn.Sequential]:
    """The circles networks as built before the layouts existed: tanh MLPs on concat inputs."""
    torch.manual_seed(seed)

    def mlp(n_in, n_out, act=nn.Tanh):
        return nn.Sequential(
            nn.Linear(n_in, 128), act(), nn.Linear(128, 128), act(), nn.Linear(128, n_out)
        )

    # the order build_networks builds them in: policy, value, critic, posterior
    return {
        "policy": mlp(10 + 3, 2),
        "value": mlp(10 + 3, 1),
        "critic": mlp(10 + 2, 1, nn.LeakyReLU),
        "posterior": mlp(10 + 2, 3),
    }


def test_circles_networks_unchanged():
    cfg = _compose()
    assert OmegaConf.to_container(cfg.model) == MODEL_BEFORE
    torch.manual_seed(0)
    nets = build_networks(cfg)
    ref = _circles_reference(0)
    for name, shapes in {
        "policy": [(128, 13), (128,), (128, 128), (128,), (2, 128), (2,)],
        "value": [(128, 13), (128,), (128, 128), (128,), (1, 128), (1,)],
        "critic": [(128, 12), (128,), (128, 128), (128,), (1, 128), (1,)],
        "posterior": [(128, 12), (128,), (128, 128), (128,), (3, 128), (3,)],
    }.items():
        assert [tuple(p.shape) for p in getattr(nets, name).parameters()] == shapes, name
    keys = list(nets.policy.state_dict())
    assert keys[0] == "module.0.module.log_std" and keys[1] == "module.0.module.body.mlp.0.weight"
    td = TensorDict(
        observation=torch.randn(6, 10),
        latent=torch.eye(3)[[0, 1, 2, 0, 1, 2]],
        action=torch.randn(6, 2),
        batch_size=[6],
    )
    obs_c, obs_a = (
        torch.cat([td["observation"], td["latent"]], -1),
        torch.cat([td["observation"], td["action"]], -1),
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = nets.policy(td.clone())
    assert torch.equal(out["loc"], ref["policy"](obs_c))
    torch.testing.assert_close(out["scale"], torch.full((6, 2), torch.tensor(-2.0).exp().item()))
    assert torch.equal(nets.value(td.clone())["state_value"], ref["value"](obs_c))
    assert torch.equal(nets.critic(td.clone())["critic_score"], ref["critic"](obs_a))
    assert torch.equal(nets.posterior(td.clone())["posterior_logits"], ref["posterior"](obs_a))


def test_an_old_run_config_builds_the_same_networks():
    """A run folder's config.yaml from before configs/model/ (model inline) still loads."""
    cfg = _compose()
    old = OmegaConf.create(OmegaConf.to_container(cfg))
    old.model = OmegaConf.create(MODEL_BEFORE)
    torch.manual_seed(0)
    new_state = build_networks(cfg).policy.state_dict()
    torch.manual_seed(0)
    old_state = build_networks(old).policy.state_dict()
    assert new_state.keys() == old_state.keys()
    assert all(torch.equal(new_state[k], old_state[k]) for k in new_state)


def test_model_config_errors_name_the_key():
    with pytest.raises(KeyError, match=r"unknown model option\(s\) \['layot'\]"):
        build_networks(_compose("+model.layot=additive"))
    with pytest.raises(ValueError, match="unknown layout 'sum'"):
        build_networks(_compose("+model.layout=sum"))
    with pytest.raises(KeyError, match="critic_conv_channels and model.critic_conv_strides"):
        build_networks(_compose("model=visual", "~model.critic_conv_strides"), task=_driving_task())
    with pytest.raises(ValueError, match=r"one per action \(2\), got \[-1.0, -2.0, -3.0\]"):
        build_networks(_compose("model.log_std=[-1.0,-2.0,-3.0]"))


def test_layouts_on_vector_states_and_builder_options():
    # the additive layout works on a vector state too (no trunk)
    pi = make_policy(
        observation_dim=10,
        action_dim=ACT,
        latent_dim=3,
        layout="additive",
        hidden=(16, 8),
        log_std=[-1.0, -2.0],
    )
    td = TensorDict(
        observation=torch.randn(4, 10), latent=torch.eye(3)[[0, 1, 2, 0]], batch_size=[4]
    )
    assert pi(td)["action"].shape == (4, ACT)
    torch.testing.assert_close(td["scale"][0], torch.tensor([-1.0, -2.0]).exp())
    v = make_value(observation_dim=10, latent_dim=3, layout="additive", hidden=(16,))
    assert isinstance(v.module, AdditiveCodeBody) and v(td)["state_value"].shape == (4, 1)
    assert body_class("concat") is StateBody
    with pytest.raises(ValueError, match="unknown layout 'additive_typo'"):
        make_policy(observation_dim=10, action_dim=ACT, latent_dim=3, layout="additive_typo")
    with pytest.raises(ValueError, match="at least one extra input"):
        AdditiveCodeBody(state_shape=(4,), extra_dims=(), out_dim=1)
    with pytest.raises(ValueError, match="at least one width"):
        AdditiveCodeBody(state_shape=(4,), extra_dims=(2,), out_dim=1, hidden=())
    body = init_head_(StateBody(state_shape=(4,), out_dim=3), std=1e-4)
    assert body.head.weight.abs().max() < 1e-3 and not body.head.bias.any()


def test_policy_aux_index_hides_the_other_aux_entries_from_the_policy_only():
    shape = (64, 7, 13)
    cfg = _compose("model=visual", f"latent.dim={LAT}", "model.policy_aux_index=[0,5]")
    nets = build_networks(cfg, task=_driving_task(shape))
    body = nets.policy.module[0].module.body
    assert isinstance(body, AuxSubset) and body.index.tolist() == [0, 5]
    assert body.body.mlp[0].in_features == 256 * 2 * 5 + 2  # 2 aux entries, not 6
    assert nets.value.module.mlp[0].in_features == 256 * 2 * 5 + AUX + LAT  # V: all of aux
    td = _driving_td(5, shape)
    assert body.head.weight.abs().max() < 1e-3  # head_init_std reaches through the wrapper
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        loc = nets.policy(td.clone())["loc"]
        moved = td.clone()
        moved["aux"][:, 1:5] += 3.0  # the previous actions: not read
        torch.testing.assert_close(nets.policy(moved)["loc"], loc)
        moved["aux"][:, 0] += 3.0  # the speed: read
        assert not torch.allclose(nets.policy(moved)["loc"], loc)
    # every other network reads the whole aux (state_dict keys unchanged for them)
    assert all(not isinstance(m, AuxSubset) for m in nets.critic.modules())
    with pytest.raises(
        ValueError, match=r"distinct entries of the 6-dim aux \(0..5\), got \[0, 6\]"
    ):
        build_networks(
            _compose("model=visual", "model.policy_aux_index=[0,6]"), task=_driving_task(shape)
        )
    with pytest.raises(ValueError, match=r"aux_index \[0\] given, but the inputs have no aux"):
        make_policy(observation_dim=4, action_dim=ACT, latent_dim=LAT, aux_index=[0])
    with pytest.raises(ValueError, match=r"aux must end in dim 6, got \(5, 4\)"):
        body(td["features"], torch.zeros(5, 4), td["latent"])


def test_posterior_indices_hide_the_speed_and_acceleration_from_q_only():
    shape = (64, 7, 13)
    cfg = _compose(
        "model=visual",
        f"latent.dim={LAT}",
        "model.posterior_aux_index=[2,4,5]",
        "model.posterior_action_index=[1]",
    )
    nets = build_networks(cfg, task=_driving_task(shape))
    body = nets.posterior.body
    assert isinstance(body, InputSubset) and body.dims == (AUX, ACT)
    assert body.body.mlp[0].in_features == 128 * 5 * 5 + 3 + 1  # 3 aux entries, 1 action
    td = _driving_td(5, shape)
    q = nets.posterior.log_prob
    logits = q(td.clone())
    moved = td.clone()
    moved["aux"][:, [0, 1, 3]] += 3.0  # the speed and the previous accelerations
    moved["action"][:, 0] = -moved["action"][:, 0]  # the acceleration
    torch.testing.assert_close(q(moved), logits)
    moved["action"][:, 1] = -moved["action"][:, 1]  # the steering: read
    assert not torch.allclose(q(moved), logits)
    # the policy, V and D read everything
    for net in (nets.policy, nets.value, nets.critic):
        assert all(not isinstance(m, InputSubset) for m in net.modules())
    with pytest.raises(
        ValueError, match=r"distinct entries of the 2-dim action \(0..1\), got \[2\]"
    ):
        build_networks(
            _compose("model=visual", "model.posterior_action_index=[2]"), task=_driving_task(shape)
        )
    with pytest.raises(ValueError, match=r"action must end in dim 2, got \(5, 3\)"):
        body(td["pixels_small"], td["aux"], torch.zeros(5, 3))
    with pytest.raises(ValueError, match="one index \\(or None\\) and one name per vector size"):
        InputSubset(body.body, index=[[0]], dims=[6, 2])


def test_standardized_vectors_fit_the_reference_statistics_and_feed_the_body_z_scores():
    torch.manual_seed(0)
    inner = StateBody(state_shape=(4,), extra_dims=(3, 2), out_dim=1)
    body = StandardizedVectors(inner, dims=(3, 2))
    aux = torch.randn(500, 3) * torch.tensor([0.03, 2.0, 0.0]) + torch.tensor([0.4, -1.0, 0.0])
    action = torch.randn(500, 2) * 0.1
    state, a, b = torch.randn(9, 4), torch.randn(9, 3), torch.randn(9, 2)
    torch.testing.assert_close(body(state, a, b), inner(state, a, b))  # identity until fitted
    body.fit(aux, action)
    torch.testing.assert_close(body.loc, torch.cat([aux.mean(0), action.mean(0)]))
    std = torch.cat([aux.std(0), action.std(0)])
    assert body.scale[2] == 1.0  # a constant entry (the crash flag in demos) keeps scale 1
    torch.testing.assert_close(body.scale[[0, 1, 3, 4]], std[[0, 1, 3, 4]])
    z_a = (a - body.loc[:3]) / body.scale[:3]
    z_b = (b - body.loc[3:]) / body.scale[3:]
    torch.testing.assert_close(body(state, a, b), inner(state, z_a, z_b))
    # buffers: saved with the weights, not parameters (untouched by optimisers and clipping)
    assert {"loc", "scale"} <= set(body.state_dict()) and _count(body) == _count(inner)
    copy = StandardizedVectors(
        StateBody(state_shape=(4,), extra_dims=(3, 2), out_dim=1), dims=(3, 2)
    )
    copy.load_state_dict(body.state_dict())
    torch.testing.assert_close(copy(state, a, b), body(state, a, b))
    with pytest.raises(ValueError, match=r"expected vectors ending in dims \(3, 2\), got"):
        body(state, a, torch.zeros(9, 3))
    with pytest.raises(ValueError, match=r"need >= 2 finite rows, got 1 rows"):
        body.fit(aux[:1], action[:1])
    with pytest.raises(ValueError, match="non-finite"):
        body.fit(torch.full((5, 3), float("nan")), action[:5])


def test_standardizing_critic_sees_a_speed_error_that_the_clipped_raw_critic_misses():
    """With WGAN's weights clipped to +-0.01, a 1-sd speed change (0.027 in aux, the turn demos'
    sd) moves the raw D by far less than the standardized D."""
    shape = (64, 7, 13)
    changes = {}
    for flag in ("null", "true"):
        torch.manual_seed(0)
        cfg = _compose(
            "model=visual", f"latent.dim={LAT}", f"model.critic_standardize_vectors={flag}"
        )
        critic = build_networks(cfg, task=_driving_task(shape)).critic
        expert = _driving_td(400, shape)
        expert["aux"] = torch.randn(400, AUX) * 0.027 + 0.4
        assert fit_critic_inputs(critic, expert) is (flag == "true")
        with torch.no_grad():
            for p in critic.parameters():
                p.uniform_(-0.01, 0.01)
            base = critic(expert[:100].clone())["critic_score"]
            moved = expert[:100].clone()
            moved["aux"][:, 0] += 0.027
            changes[flag] = (critic(moved)["critic_score"] - base).abs().mean().item()
    assert changes["true"] > 10 * changes["null"], changes
    with pytest.raises(KeyError, match=r"lacks the critic's inputs \['aux'\]"):
        fit_critic_inputs(critic, expert.exclude("aux"))


@pytest.mark.parametrize(
    ("shape", "channels", "strides"),
    [
        ((1024, 7, 13), (256, 256), (1, 2)),
        ((3, 50, 50), (32, 64, 128), (2, 2, 2)),
        ((128, 14, 25), (16, 16), (1, 2)),
    ],
)
def test_conv_trunk_size_matches_its_output(shape, channels, strides):
    trunk, size = conv_trunk(shape, conv_channels=channels, conv_strides=strides)
    assert trunk(torch.zeros(2, *shape)).shape == (2, size)


def test_conv_trunk_too_small_names_the_shape():
    with pytest.raises(ValueError, match=r"\(8, 3, 3\) is too small"):
        conv_trunk((8, 3, 3), conv_channels=(4, 4), conv_strides=(1, 2))

"""The visual pipeline's wiring: held-out demonstrations, the driving tasks' frozen trunk
(``env.features``), their cached expert features, the visual presets, and the ego sequence of a
rollout whose episode ends early."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from test_driving_tasks import _env_config
from test_toy_task import toy_config
from torchrl.envs.utils import check_env_specs

import infogail_trl.cli.train as train_cli
import infogail_trl.experiment as experiment
from infogail_trl import load_run
from infogail_trl.cli.train import run_training
from infogail_trl.data import DemoWriter, load_demos
from infogail_trl.data.feature_cache import feature_cache_key
from infogail_trl.envs.driving import AUX_DIM, EGO_FIELDS
from infogail_trl.experiment import build_networks, build_task, load_expert_demos
from infogail_trl.tasks import load_task, make_latent
from infogail_trl.tasks.driving import _ego_sequence, _episode_egos, _episode_ends

WIDTH, HEIGHT = 64, 32
#: a small trunk for 64x32 frames: resnet18 to layer1 on 16x32 frames, [64, 4, 8] features
FEATURES = {
    "arch": "resnet18",
    "layer": "layer1",
    "weights": None,
    "seed": 0,
    "resize": [16, 32],
    "batch_size": 4,
}


def _pass_task(**overrides):
    return load_task(
        _env_config("pass", frame={"width": WIDTH, "height": HEIGHT}, horizon=20, **overrides)
    )


def _write_pass_demos(path: Path, *, episodes_per_mode: int = 5, steps: int = 3) -> Path:
    """Synthetic demonstrations of pass with 64x32 frames (a person's recording, for the file
    check: the scripted expert needs ~60 steps to pass)."""
    g = torch.Generator().manual_seed(0)
    config = {"episodes": episodes_per_mode, "seed": 0, "width": WIDTH, "height": HEIGHT}
    recorder = {"env": "pass", "kind": "human", "config": {**config, "small_size": 50}}
    with DemoWriter(path, metadata={"recorder": recorder, "mode_names": ["left", "right"]}) as w:
        for episode in range(2 * episodes_per_mode):

            def frames(*shape):
                return torch.randint(0, 256, (steps, *shape), generator=g, dtype=torch.uint8)

            w.write_episode(
                TensorDict(
                    pixels=frames(3, HEIGHT, WIDTH),
                    pixels_small=frames(3, 50, 50),
                    aux=torch.randn(steps, AUX_DIM, generator=g),
                    ego=torch.randn(steps, len(EGO_FIELDS), generator=g),
                    action=torch.randn(steps, 2, generator=g),
                    mode=torch.full((steps,), episode % 2),
                    batch_size=[steps],
                )
            )
    return path


@pytest.fixture(scope="module")
def pass_demos(tmp_path_factory) -> Path:
    return _write_pass_demos(tmp_path_factory.mktemp("pass") / "pass.mcap")


def _demos_config(path: Path, **demos) -> dict:
    return {"path": str(path), "episodes_per_mode": 5, "seed": 0, **demos}


# ------------------------------------------------------------------ held-out demonstrations
def _episodes(demos) -> set[int]:
    return set(demos["episode"].tolist())


def test_no_share_holds_nothing_out():
    cfg = experiment.compose_config()  # circles
    task = build_task(cfg)
    assert task.heldout_share == 0.0
    demos = TensorDict(
        episode=torch.arange(4).repeat_interleave(2),
        mode=torch.arange(4).remainder(2).repeat_interleave(2),
        batch_size=[8],
    )
    train, heldout = task.split_demos(demos)
    assert train is demos and heldout is demos


def test_a_share_holds_whole_episodes_of_each_mode_out(pass_demos):
    task = _pass_task(features=None, demos=_demos_config(pass_demos, heldout_share=0.3))
    assert task.heldout_share == 0.3
    demos = task.load_demos()
    train, heldout = task.split_demos(demos)
    assert _episodes(train).isdisjoint(_episodes(heldout))
    assert _episodes(train) | _episodes(heldout) == _episodes(demos) == set(range(10))
    assert train.shape[0] + heldout.shape[0] == demos.shape[0]
    for part in (train, heldout):
        assert set(part["mode"].tolist()) == {0, 1}
        for e in _episodes(part):  # whole episodes: every step of each
            assert (part["episode"] == e).sum() == (demos["episode"] == e).sum()
    again, _ = task.split_demos(demos)
    assert torch.equal(again["episode"], train["episode"])  # seeded: the same split
    other = _pass_task(features=None, demos=_demos_config(pass_demos, heldout_share=0.3, seed=0))
    other.config["demos"]["split_seed"] = 1
    assert _episodes(other.split_demos(demos)[1]) != _episodes(heldout)


@pytest.mark.parametrize("share", [1.0, -0.1])
def test_a_share_out_of_range_raises(share):
    task = _pass_task(features=None, demos={"path": "x.mcap", "heldout_share": share})
    with pytest.raises(ValueError, match=rf"heldout_share must be in \[0, 1\), got {share}"):
        task.split_demos(TensorDict(batch_size=[0]))


def _toy_config_with_share(data_root: Path, share: float = 0.3):
    cfg = toy_config(data_root)
    OmegaConf.update(cfg, "env.demos.heldout_share", share, force_add=True)
    return cfg


def test_load_expert_demos_splits(tmp_path):
    cfg = _toy_config_with_share(tmp_path)
    every = load_expert_demos(cfg)
    train, heldout = (load_expert_demos(cfg, split=s) for s in ("train", "heldout"))
    assert _episodes(train).isdisjoint(_episodes(heldout)) and len(_episodes(heldout)) > 0
    assert _episodes(train) | _episodes(heldout) == _episodes(every)
    with pytest.raises(ValueError, match="split must be one of"):
        load_expert_demos(cfg, split="test")


def test_training_imitates_the_train_split_and_scores_the_heldout_one(tmp_path, monkeypatch):
    cfg = _toy_config_with_share(tmp_path)
    seen: dict = {}
    real_build, real_evaluate_fn = train_cli.build_trainer, experiment.make_evaluate_fn

    def build_trainer(cfg, **kwargs):
        seen["trainer"] = real_build(cfg, **kwargs)
        seen.update(expert=kwargs["expert"], heldout=kwargs["heldout"])
        return seen["trainer"]

    def make_evaluate_fn(cfg, *, expert, **kwargs):
        seen["scored"] = expert
        return real_evaluate_fn(cfg, expert=expert, **kwargs)

    monkeypatch.setattr(train_cli, "build_trainer", build_trainer)
    monkeypatch.setattr(experiment, "make_evaluate_fn", make_evaluate_fn)
    metrics = run_training(cfg, tmp_path / "run")
    expert, heldout = seen["expert"], seen["heldout"]
    assert _episodes(expert).isdisjoint(_episodes(heldout))
    assert len(_episodes(heldout)) == 2  # one of each mode's 4
    assert set(heldout["mode"].tolist()) == {0, 1}
    assert seen["scored"] is heldout  # the posterior is scored on the held-out episodes
    # the trainer imitates the train split only (modes dropped)
    assert seen["trainer"].expert_data.shape[0] == expert.shape[0] == 6 * 8
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["heldout_pairs"] == metrics["heldout_pairs"] == heldout.shape[0] == 2 * 8
    assert saved["expert_pairs"] == expert.shape[0]
    run = load_run(tmp_path / "run")
    assert _episodes(run.expert()) == _episodes(heldout)  # the default split: held out
    assert _episodes(run.expert(split="train")) == _episodes(expert)


# ------------------------------------------------------------------ the driving tasks' trunk
def test_features_set_the_policy_inputs():
    raw, visual = _pass_task(features=None), _pass_task(features=FEATURES)
    assert raw.features_transform() is None and raw.feature_shape is None
    assert raw.inputs.observation_key == "pixels"
    assert raw.inputs.observation_shape == (3, HEIGHT, WIDTH)
    assert visual.inputs.observation_key == "features"
    assert visual.inputs.observation_shape == visual.feature_shape == (64, 4, 8)
    for task in (raw, visual):  # D and Q read the small frame either way
        assert task.inputs.critic_observation_key == "pixels_small"
        assert task.inputs.critic_observation_shape == (3, 50, 50)
        assert task.demo_keys() == ["pixels", "pixels_small", "aux", "action", "ego", "mode"]
    trunk = visual.features_transform()
    assert trunk.resize == (16, 32) and trunk.weights_source == "random(seed=0)"
    assert [type(t).__name__ for t in visual.transforms()] == ["FrameResize", "ResNetFeatures"]
    assert [type(t).__name__ for t in raw.transforms()] == ["FrameResize"]


def test_unknown_feature_options_raise():
    task = _pass_task(features={**FEATURES, "lyaer": "layer2"})
    with pytest.raises(ValueError, match=r"unknown env.features options \['lyaer'\]"):
        task.features_transform()


def test_the_env_with_the_trunk():
    task = _pass_task(features=FEATURES)
    env = task.make_env(batch_size=1, seed=0, latent=make_latent({"dim": 2}, seed=0))
    check_env_specs(env)
    td = env.rollout(3, break_when_any_done=False)
    assert td["features"].shape == (1, 3, *task.feature_shape)
    assert td["features"].dtype == torch.float32
    expected = task.features_transform()._featurize_tensor(td["pixels"].flatten(0, 1))
    torch.testing.assert_close(td["features"].flatten(0, 1), expected)
    kept = task.trajectories(td.set("code_index", td["latent"].argmax(-1)))
    assert kept["ego"].shape == (1, 4, len(EGO_FIELDS)) and "frames" in kept


def test_demo_features_replace_the_pixels_and_are_cached(pass_demos):
    task = _pass_task(features=FEATURES, demos=_demos_config(pass_demos))
    demos = task.load_demos()
    assert "pixels" not in demos.keys() and demos["features"].shape == (30, 64, 4, 8)
    assert {"pixels_small", "aux", "action", "ego", "mode", "episode"} <= set(demos.keys())
    pixels = load_demos(pass_demos, keys=["pixels"])["pixels"]
    expected = task.features_transform()._featurize_tensor(pixels)
    torch.testing.assert_close(demos["features"].contiguous(), expected)
    key = feature_cache_key(pass_demos, task.features_transform())
    assert (Path(f"{pass_demos}.features") / key / "checksum.json").is_file()
    assert torch.equal(task.load_demos()["features"], demos["features"])  # from the cache


@pytest.mark.parametrize("name", ["pass", "turn"])
def test_the_visual_presets_build(name):
    cfg = experiment.compose_config(f"experiment={name}")
    task = build_task(cfg)
    assert task.heldout_share == 0.3 and task.inputs.observation_key == "features"
    nets = build_networks(cfg, task=task)
    n = 2
    td = TensorDict(
        features=torch.zeros(n, *task.feature_shape),
        pixels_small=torch.zeros(n, 3, 50, 50, dtype=torch.uint8),
        aux=torch.zeros(n, AUX_DIM),
        latent=torch.eye(int(cfg.latent.dim))[:n],
        batch_size=[n],
    )
    assert nets.policy(td.clone())["action"].shape == (n, 2)
    assert "state_value" in nets.value(td.clone()).keys()


@pytest.mark.parametrize("name", ["pass", "turn", "traffic"])
def test_the_faithful_profile_builds_the_authors_networks(name):
    """``profile=faithful`` (for a GPU; ImageNet weights, here replaced by a random init): the
    ResNet-50 layer3 map of the full frame, 1024x7x13, into the 256-wide policy convs."""
    cfg = experiment.compose_config(
        f"experiment={name}", "profile=faithful", "env.features.weights=null"
    )
    assert (cfg.trainer.iterations, cfg.trainer.bc_epochs) == (500, 5000)
    task = build_task(cfg)
    assert task.frame_shape == (3, 110, 200) and task.feature_shape == (1024, 7, 13)
    trunk = task.features_transform()
    frames = torch.randint(0, 256, (2, *task.frame_shape), dtype=torch.uint8)
    features = trunk(TensorDict(pixels=frames, batch_size=[2]))["features"]
    assert features.shape == (2, 1024, 7, 13)
    nets = build_networks(cfg, task=task)
    td = TensorDict(
        features=features,
        pixels_small=torch.zeros(2, 3, 50, 50, dtype=torch.uint8),
        aux=torch.zeros(2, AUX_DIM),
        latent=torch.eye(int(cfg.latent.dim))[:2] if cfg.latent.dim > 1 else torch.ones(2, 1),
        batch_size=[2],
    )
    assert nets.policy(td.clone())["action"].shape == (2, 2)
    first_conv = next(m for m in nets.policy.modules() if isinstance(m, torch.nn.Conv2d))
    assert (first_conv.in_channels, first_conv.out_channels) == (1024, 256)


def _quick_pass_trainer(demos: Path, run_dir: Path):
    cfg = experiment.compose_config(
        "experiment=pass",
        "profile=quick",
        f"data_root={run_dir.parent}",
        f"env.demos.path={demos}",
        "env.demos.episodes_per_mode=5",
        "env.horizon=8",
        "env.features.batch_size=4",
        "trainer.checkpoint_every=1",
    )
    return experiment.build_trainer(cfg, evaluate=False, run_dir=run_dir)


def test_a_resumed_driving_run_draws_the_scenarios_of_an_uninterrupted_one(
    pass_demos, tmp_path, caplog
):
    """highway-env draws each episode's scenario from its envs' numpy generators: the checkpoint
    holds them, so a resume collects what an uninterrupted run collects, frames included."""
    straight = _quick_pass_trainer(pass_demos, tmp_path / "a")
    straight.pretrain_bc()
    straight.train_iteration()
    ckpt = tmp_path / "iteration1.pt"
    (tmp_path / "a" / "checkpoint.pt").rename(ckpt)
    assert len(torch.load(ckpt, weights_only=False)["rng"]["env_numpy"]) == 2  # 2 envs
    expected = straight.collect()

    resumed = _quick_pass_trainer(pass_demos, tmp_path / "b")
    resumed.train_iteration()
    resumed.collect()  # its envs' generators two batches on: the checkpoint must set them back
    resumed.load_checkpoint(ckpt)
    got = resumed.collect()
    assert not torch.equal(got["pixels_small"][:, 0], got["pixels_small"][:, -1])  # it drove
    for key in ("pixels_small", "aux", "action", ("next", "pixels_small")):
        assert torch.equal(got[key], expected[key]), key
    older = torch.load(ckpt, weights_only=False)
    del older["rng"]["env_numpy"]  # a checkpoint written before the generators were kept
    with caplog.at_level("WARNING", logger="infogail_trl.trainer"):
        resumed.load_state_dict(older)
    assert "the resume draws other episodes" in caplog.text


def test_a_profile_cuts_one_task_only_through_its_budget_file():
    """configs/budget/<profile>_<env>.yaml: cpu_traffic cuts traffic's envs and iterations
    (and keeps the experiment's BC), cpu_turn raises turn's iterations; pass under the same
    profile keeps its own (no budget file for it)."""

    composed = experiment.compose_config
    traffic, traffic_cpu = (
        composed("experiment=traffic"),
        composed("experiment=traffic", "profile=cpu"),
    )
    assert (traffic.env.n_envs, traffic.trainer.iterations) == (10, 150)
    assert (traffic_cpu.env.n_envs, traffic_cpu.trainer.iterations) == (4, 40)
    assert traffic_cpu.trainer.critic_steps == 5  # the cpu profile's cut, before the budget's
    assert traffic_cpu.trainer.posterior_steps == 0  # no code: nothing for Q to infer
    # traffic's BC is the experiment's (the authors'), not the profile's cut, in every row
    for row in ("traffic", "traffic_gail", "traffic_no_ra", "traffic_bc"):
        bc = composed(f"experiment={row}", "profile=cpu").trainer
        assert (bc.bc_epochs, bc.bc_batch_size) == (50, 500), row
    pass_cpu = composed("experiment=pass", "profile=cpu")
    assert (pass_cpu.trainer.bc_epochs, pass_cpu.trainer.bc_batch_size) == (10, 256)
    assert (pass_cpu.env.n_envs, pass_cpu.trainer.iterations) == (10, 60)
    # cpu_turn: 120 iterations for every turn row; the quick profile has no turn budget file
    for row in ("turn", "turn_gail", "turn_bc"):
        turn_cpu = composed(f"experiment={row}", "profile=cpu")
        assert (turn_cpu.env.n_envs, turn_cpu.trainer.iterations) == (10, 120)
        assert list(turn_cpu.model.posterior_aux_index) == [2, 4, 5]
        assert list(turn_cpu.model.posterior_action_index) == [1]
    assert composed("experiment=turn", "profile=quick").trainer.iterations != 120
    assert composed("experiment=traffic_bc", "profile=quick").env.horizon == 20
    # reward augmentation is a config group: lane_speed on traffic, none elsewhere
    assert traffic.trainer.lambda_env == 1.0 and pass_cpu.trainer.lambda_env == 0.0
    assert composed("experiment=traffic", "reward_augmentation=none").trainer.lambda_env == 0.0
    assert composed("experiment=pass", "reward_augmentation=lane_speed").trainer.lambda_env == 1.0
    # every Table 2 row builds its task and networks (a 1-value code)
    for row in ("traffic", "traffic_no_wgan", "traffic_no_ra", "traffic_no_rb", "traffic_gail"):
        cfg = composed(f"experiment={row}")
        assert build_task(cfg).scenario == "traffic" and cfg.latent.dim == 1
        assert cfg.eval.seed_offset == 1_000_000 and cfg.trainer.lambda_info == 0.0


def test_wgan_gp_swaps_the_critic_of_the_wgan_rows_of_table_2_alone():
    """`wgan=gp` on the command line: InfoGAIL, \\RA and \\RB get WGAN-GP; the GAN rows' configs
    are the default's, key for key (so their runs serve both tables)."""

    def composed(*overrides):
        return OmegaConf.to_container(
            experiment.compose_config(*overrides, "profile=cpu"), resolve=False
        )

    for row in ("traffic", "traffic_no_ra", "traffic_no_rb"):
        clip, gp = composed(f"experiment={row}"), composed(f"experiment={row}", "wgan=gp")
        assert (clip["trainer"]["critic_loss"], clip["trainer"]["critic_lr"]) == ("wgan", 5e-5)
        assert clip["trainer"]["critic_clip"] == 0.01
        assert (gp["trainer"]["critic_loss"], gp["trainer"]["critic_lr"]) == ("wgan_gp", 1e-3)
        gp["trainer"].update(critic_loss="wgan", critic_lr=5e-5)
        assert gp == clip  # nothing else changes
    for row in ("traffic_no_wgan", "traffic_gail"):
        default = composed(f"experiment={row}")
        assert default["trainer"]["critic_loss"] == "gan"
        assert composed(f"experiment={row}", "wgan=gp") == default
    for row in ("pass", "turn_gail"):  # the visual presets' WGAN critics too
        assert composed(f"experiment={row}", "wgan=gp")["trainer"]["critic_loss"] == "wgan_gp"
    # on a GAN preset (circles) a wgan choice brings the Wasserstein reward -D with it: the
    # GAN's log-odds reward of a Wasserstein score is refused (check_reward_pair)
    for choice, loss in (("gp", "wgan_gp"), ("clip", "wgan")):
        cfg = experiment.compose_config("experiment=circles", f"wgan={choice}")
        config = experiment.trainer_config(cfg)
        assert (config.critic_loss, config.critic_reward) == (loss, "wgan"), choice


# ------------------------------------------------------------------ the ego sequence
def _rollout(n: int = 3, steps: int = 5) -> TensorDict:
    ego = torch.arange(n * steps * 8, dtype=torch.float32).view(n, steps, 8)
    flag = torch.zeros(n, steps, 1, dtype=torch.bool)
    td = TensorDict(
        ego=ego,
        code_index=torch.arange(n)[:, None].expand(n, steps),
        next=TensorDict(ego=ego + 1000, done=flag, terminated=flag.clone(), batch_size=[n, steps]),
        batch_size=[n, steps],
    )
    td["next", "done"][0, 2] = td["next", "terminated"][0, 2] = True  # 0 crashes at step 2
    td["next", "done"][1, 1] = True  # 1 is truncated at step 1, then crashes at step 3
    td["next", "done"][1, 3] = td["next", "terminated"][1, 3] = True
    td["ego"][0, 3] = -1.0  # 0's reset state, after its crash
    return td  # 2 runs to the end


def test_the_ego_sequence_ends_where_the_episode_ended():
    td = _rollout()
    seq = _ego_sequence(td)
    assert seq.shape == (3, 6, 8)
    assert torch.equal(seq[:, 0], td["ego"][:, 0])
    assert torch.equal(seq[:, 1:], td["next", "ego"])
    assert torch.equal(seq[0, 3], td["next", "ego"][0, 2])  # where it crashed, not the reset
    length, crashed = _episode_ends(td, seq.shape[1])
    assert length.tolist() == [4, 3, 6] and crashed.tolist() == [True, False, False]
    egos, alive = _episode_egos(td)
    assert [e.shape[0] for e in egos] == [4, 3, 6] and alive == [False, True, True]
    assert torch.equal(egos[0][-1], td["next", "ego"][0, 2])
    kept = _pass_task(features=None).trajectories(td)
    assert set(kept) == {"ego", "code_index", "length", "crashed"}  # no pixels: no frames
    assert kept["length"].tolist() == [4, 3, 6] and kept["code_index"].tolist() == [0, 1, 2]


def test_the_ego_sequence_of_demonstrations():
    td = _rollout().exclude("next")  # demonstrations: no next ego, no done flags
    seq = _ego_sequence(td)
    assert torch.equal(seq, td["ego"])
    length, crashed = _episode_ends(td, seq.shape[1])
    assert length.tolist() == [5, 5, 5] and not crashed.any()
    with pytest.raises(ValueError, match=r"must be \[n_traj, T\], got batch \(15,\)"):
        _episode_ends(td.reshape(-1), 5)
    with pytest.raises(KeyError, match="lacks 'ego'"):
        _ego_sequence(td.exclude("ego"))

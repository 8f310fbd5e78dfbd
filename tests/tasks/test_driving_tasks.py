"""The driving tasks: config files, env through the task, recording, demos, mode metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs
from torchvision.transforms.functional import resize
from torchvision.transforms.v2.functional import resize_image

import infogail_trl.tasks.driving as driving
from infogail_trl.cli.record import main as record_main
from infogail_trl.data import DemoWriter, demo_info, load_demos, read_demo_metadata, record_demos
from infogail_trl.tasks import load_task, make_latent
from infogail_trl.tasks.driving import PassTask, TurnTask, record_driving_demos

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "env"
FRAME = ["--width", "64", "--height", "32"]


def _env_config(name: str, **overrides) -> dict:
    cfg = OmegaConf.create({"env": OmegaConf.load(CONFIGS / f"{name}.yaml")})
    env = OmegaConf.to_container(cfg, resolve=True)["env"]
    env.update(overrides)
    return env


def _assert_the_viewer_shows_frames(path: Path, png: Path, *, episode: int = 0) -> None:
    """``infogail-demos view`` draws the file's frames as images: the sheet holds highway-env's
    grey ground and its yellow cars (none of either on a sheet of black frames)."""
    from matplotlib.image import imread

    from infogail_trl.cli.demos import main as demos_main

    assert ("pixels",) in demo_info(path).image_keys  # frames shown as images by MCAP viewers
    assert demos_main(["view", str(path), "--episode", str(episode), "--out", str(png)]) == 0
    sheet = np.round(imread(png)[..., :3] * 255)
    grey = (np.abs(sheet - 100) <= 2).all(-1).mean()
    cars = (np.abs(sheet - [200, 200, 0]) <= 8).all(-1).sum()
    assert grey > 0.05 and cars > 50, f"{png.name}: {grey:.1%} grey pixels, {cars} car pixels"


@pytest.mark.parametrize("name, horizon", [("pass", 100), ("turn", 100), ("traffic", 500)])
def test_config_files_build_their_tasks(name, horizon):
    task = load_task(_env_config(name))
    assert task.can_terminate and task.horizon == horizon
    inputs = task.inputs
    if task.config.get("features"):  # the policy reads the frozen trunk's features of pixels
        features = task.features_transform().feature_shape((3, 110, 200))
        assert inputs.observation_key == "features"
        assert inputs.observation_shape == tuple(features)
    else:
        assert inputs.observation_key == "pixels" and inputs.observation_shape == (3, 110, 200)
    assert inputs.critic_observation_key == "pixels_small"
    assert inputs.critic_observation_shape == (3, 50, 50) and inputs.aux_dim == 6
    assert task.gym_config()["duration"] == horizon / 10
    assert task.demo_path(data_root="/x").name.startswith(f"{name}_")


def test_task_env_specs_small_frame_from_the_same_frame_and_seeds():
    task = load_task(_env_config("turn", frame={"width": 64, "height": 32}, horizon=30))
    env = task.make_env(batch_size=2, seed=3, latent=make_latent({"dim": 2}, seed=0))
    check_env_specs(env)
    td = env.rollout(6, break_when_any_done=False)
    assert td.shape == (2, 6) and td["latent"].shape == (2, 6, 2)
    frames, small = td["pixels"].flatten(0, 1), td["pixels_small"].flatten(0, 1)
    assert small.dtype == torch.uint8
    assert torch.equal(small, resize_image(frames, [50, 50], antialias=True))
    # within one grey level of torchrl's Resize (torchvision's v1 resize, through float32)
    float_path = resize(frames, [50, 50], antialias=True)
    assert (small.int() - float_path.int()).abs().max() <= 1
    rollouts = []
    for _ in range(2):  # two fresh envs with the same seed: the same episodes
        fresh = task.make_env(batch_size=2, seed=3, latent=make_latent({"dim": 2}, seed=0))
        torch.manual_seed(0)
        rollouts.append(fresh.rollout(6, break_when_any_done=False))
    a, b = rollouts
    assert torch.equal(a["pixels"], b["pixels"]) and torch.equal(a["ego"], b["ego"])
    assert not torch.equal(a["ego"][0], a["ego"][1])  # the two envs differ


def test_infogail_record_writes_viewable_successful_demos(tmp_path, capsys):
    out = tmp_path / "pass.mcap"
    argv = ["--env", "pass", "--episodes-per-mode", "2", "--horizon", "60", *FRAME]
    assert record_main([*argv, "--out", str(out)]) == 0
    assert "4 episodes, 240 steps" in capsys.readouterr().out
    info = demo_info(out)
    assert info.complete and info.metadata["mode_names"] == ["left", "right"]
    demos = load_demos(out)
    assert demos["pixels"].shape[1:] == (3, 32, 64) and demos["pixels_small"].shape[1:] == (
        3,
        50,
        50,
    )
    assert demos["mode"].tolist() == [0] * 60 + [1] * 60 + [0] * 60 + [1] * 60
    assert not demos[("next", "terminated")].any()
    # every written demo followed its mode: the task scores them as their own modes
    task = PassTask({"n_envs": 1, "horizon": 60})
    episodes = torch.stack([demos[demos["episode"] == e] for e in range(4)])
    metrics = task.mode_metrics(episodes, episodes["mode"][:, 0], 2)
    assert metrics["modes_reproduced"] == 2 and metrics["code_consistency"] == 1.0
    assert metrics["crash_rate"] == 0.0 and metrics["mean_distance"] > 100
    no_flags = task.mode_metrics(episodes.exclude("next"), episodes["mode"][:, 0], 2)
    assert no_flags["code_consistency"] == 1.0  # loaded without done flags: whole episodes
    # and a person can look at them: the viewer draws an episode's frames and traces
    _assert_the_viewer_shows_frames(out, tmp_path / "pass_episode1.png", episode=1)


def test_mode_metrics_of_random_rollouts_count_crashes_and_no_mode():
    task = load_task(_env_config("turn", frame={"width": 32, "height": 16}, horizon=40))
    env = task.make_env(batch_size=2, seed=0, latent=make_latent({"dim": 2}, seed=0))
    steer = torch.tensor([[0.0, 1.0], [0.0, -1.0]])  # full steering, right and left: off the road
    rollout = env.rollout(40, lambda td: td.set("action", steer), break_when_any_done=False)
    rollout.set("code_index", rollout["latent"].argmax(-1))
    metrics = task.mode_metrics(rollout, rollout["code_index"][:, 0], 2)
    assert metrics["crash_rate"] == 1.0 and metrics["trajectory_mode"] == [-1, -1]
    assert metrics["modes_reproduced"] == 0
    assert task.trajectories(rollout)["ego"].shape == (2, 41, 8)


def test_failed_demonstrations_are_never_written(tmp_path):
    out = tmp_path / "turn.mcap"
    slow = json.dumps({"expert": {"speed": [0.5, 0.5]}})  # never reaches the curve: no lane
    writer = DemoWriter(out, metadata={"mode_names": ["inner", "outer"]})
    with pytest.raises(RuntimeError, match="inner expert failed 3 times"), writer:
        record_driving_demos(
            writer,
            env="turn",
            episodes_per_mode=1,
            horizon=30,
            seed=0,
            width=32,
            height=16,
            config=slow,
            max_failures=2,
        )
    assert demo_info(out).episodes == 0


def test_failures_are_retried_with_new_seeds(tmp_path, monkeypatch):
    real, calls = driving._expert_episode, []

    def flaky(torch_env, gym_env, expert, env_seed, horizon, **options):
        calls.append(env_seed)
        if len(calls) % 2:
            return None
        return real(torch_env, gym_env, expert, env_seed, horizon, **options)

    monkeypatch.setattr(driving, "_expert_episode", flaky)
    with DemoWriter(tmp_path / "p.mcap", metadata={"mode_names": ["left", "right"]}) as w:
        failures = record_driving_demos(
            w, env="pass", episodes_per_mode=1, horizon=60, seed=0, width=32, height=16
        )
    assert failures == {"left": 1, "right": 1} and len(set(calls)) == 4
    demos = load_demos(tmp_path / "p.mcap")
    assert sorted(set(demos["episode_seed"].tolist())) == sorted(calls[1::2])


def test_an_interrupted_recording_keeps_its_complete_demonstrations(tmp_path, monkeypatch):
    real, calls = driving._expert_episode, []

    def interrupted(*args, **options):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **options)

    monkeypatch.setattr(driving, "_expert_episode", interrupted)
    out = tmp_path / "pass.mcap"
    with pytest.raises(KeyboardInterrupt):
        record_demos(out, env="pass", episodes_per_mode=5, horizon=60, width=32, height=16)
    demos = load_demos(out)
    assert demos["episode"].unique().tolist() == [0, 1] and demos.shape[0] == 120


def test_intended_labels_are_the_commands_the_noise_moved_the_car_away_from(tmp_path):
    """Same seeds, same drive: the frames and aux agree, only the recorded action differs."""
    options = dict(env="pass", episodes_per_mode=1, horizon=60, width=32, height=16)
    record_demos(tmp_path / "executed.mcap", **options)
    record_demos(tmp_path / "intended.mcap", labels="intended", **options)
    executed, intended = (
        load_demos(tmp_path / "executed.mcap"),
        load_demos(tmp_path / "intended.mcap"),
    )
    for key in ("pixels", "aux", "ego"):
        torch.testing.assert_close(intended[key], executed[key])
    steps = executed["step"].reshape(-1) < 59  # aux at t + 1 holds the action applied at t
    applied = executed["aux"][1:, 1:3][steps[:-1]]
    torch.testing.assert_close(executed["action"][:-1][steps[:-1]], applied)
    noise = (intended["action"] - executed["action"]).abs()
    assert 0.01 < noise.mean() < 0.2  # the OU noise: sigma 0.06 / 0.08 per step, theta 0.3
    assert read_demo_metadata(tmp_path / "intended.mcap")["expert"]["labels"] == "intended"
    with pytest.raises(ValueError, match="labels must be one of"):
        record_demos(tmp_path / "bad.mcap", labels="noisy", **options)


def test_the_recording_noise_is_a_config_option_and_zero_noise_executes_the_command(tmp_path):
    """``{"noise": {"sigma": [acc, steer]}}`` sets the expert's OU noise: without noise the
    executed action is the command; more steering noise moves the car more (DART's knob)."""
    options = dict(env="pass", episodes_per_mode=1, horizon=40, width=32, height=16)
    quiet = json.dumps({"noise": {"sigma": [0.0, 0.0]}})
    record_demos(tmp_path / "executed.mcap", config=quiet, **options)
    record_demos(tmp_path / "intended.mcap", config=quiet, labels="intended", **options)
    executed, intended = (load_demos(tmp_path / n) for n in ("executed.mcap", "intended.mcap"))
    torch.testing.assert_close(intended["action"], executed["action"])
    assert read_demo_metadata(tmp_path / "executed.mcap")["expert"]["noise"] == {
        "theta": 0.3,
        "sigma": [0.0, 0.0],
    }

    def executed_minus_command(config: str) -> float:  # aux at t + 1 holds the action of t
        record_demos(
            tmp_path / "x.mcap", config=config, labels="intended", overwrite=True, **options
        )
        demos = load_demos(tmp_path / "x.mcap")
        return float((demos["aux"][1:, 2] - demos["action"][:-1, 1]).abs().mean())

    default, loud = (
        executed_minus_command(json.dumps(c)) for c in ({}, {"noise": {"sigma": [0.06, 0.24]}})
    )
    assert loud > 2 * default > 0.02  # three times the steering noise
    for bad, match in (
        ({"noise": {"sd": [0.1, 0.1]}}, "'noise' must be an object with keys 'theta'"),
        ({"noise": {"sigma": 0.1}}, r"noise.sigma must be \[acc, steer\]"),
    ):
        with pytest.raises(ValueError, match=match):
            record_demos(tmp_path / "bad.mcap", config=json.dumps(bad), **options)


def test_the_tasks_expert_noise_goes_to_the_recorder_only_when_set():
    cfg = {
        "n_envs": 1,
        "horizon": 40,
        "frame": {"width": 32, "height": 16},
        "demos": {"path": "t.mcap"},
    }
    assert "noise" not in json.loads(TurnTask(cfg).recorder_config()["config"])  # old files match
    noisy = TurnTask({**cfg, "expert_noise": OmegaConf.create({"sigma": [0.06, 0.24]})})
    assert json.loads(noisy.recorder_config()["config"])["noise"] == {"sigma": [0.06, 0.24]}


def test_ensure_demos_records_once_then_checks_the_config(tmp_path):
    cfg = {
        "n_envs": 1,
        "horizon": 40,
        "frame": {"width": 32, "height": 16},
        "scenario": {"straight": 20.0},
        "expert": {"switch_s": [5.0, 10.0]},
        "demos": {"path": "t.mcap", "episodes_per_mode": 1, "seed": 1},
    }
    path = TurnTask(cfg).demo_path(data_root=tmp_path)
    first = TurnTask(cfg).ensure_demos(path)
    mtime = first.stat().st_mtime_ns
    assert TurnTask(cfg).ensure_demos(path).stat().st_mtime_ns == mtime
    loaded = TurnTask(cfg).load_demos(data_root=tmp_path)
    assert set(loaded.keys()) >= {"pixels", "pixels_small", "aux", "action", "mode", "ego"}
    other = {**cfg, "demos": {**cfg["demos"], "seed": 2}}
    with pytest.raises(ValueError, match="seed: file has 1, requested 2"):
        TurnTask(other).ensure_demos(path)
    dart = {**cfg, "demos": {**cfg["demos"], "labels": "intended"}}
    with pytest.raises(ValueError, match="labels: file has 'executed', requested 'intended'"):
        TurnTask(dart).ensure_demos(path)


def test_a_file_recorded_before_an_option_existed_has_its_default(tmp_path):
    from infogail_trl.data import get_recorder
    from infogail_trl.tasks.driving import ensure_driving_demos

    path = tmp_path / "old.mcap"
    options = {"episodes_per_mode": 1, "horizon": 40, "seed": 0, "width": 32, "height": 16}
    older = {k: v for k, v in get_recorder("pass").resolve(options).items() if k != "labels"}
    with DemoWriter(path, metadata={"recorder": {"env": "pass", "config": older}}) as w:
        w.write_episode(TensorDict(action=torch.zeros(3, 2), batch_size=[3]))
    assert ensure_driving_demos(path, env="pass", **options) == path  # labels: executed
    with pytest.raises(ValueError, match="labels: file has 'executed', requested 'intended'"):
        ensure_driving_demos(path, env="pass", **options, labels="intended")


def test_a_human_recording_of_the_same_frames_is_the_tasks_demos(tmp_path):
    from infogail_trl.tasks.driving import ensure_driving_demos

    path = tmp_path / "me.mcap"
    wanted = {"width": 32, "height": 16, "small_size": 50}
    recorder = {"env": "pass", "kind": "human", "config": {"episodes": 1, "seed": 0, **wanted}}
    with DemoWriter(path, metadata={"recorder": recorder, "mode_names": ["left", "right"]}) as w:
        w.write_episode(
            TensorDict(
                action=torch.zeros(3, 2), mode=torch.zeros(3, dtype=torch.long), batch_size=[3]
            )
        )
    options = {"episodes_per_mode": 40, "horizon": 100, "seed": 0, **wanted}
    assert ensure_driving_demos(path, env="pass", **options) == path
    with pytest.raises(ValueError, match="width: file has 32, requested 64"):
        ensure_driving_demos(path, env="pass", **{**options, "width": 64})
    with pytest.raises(ValueError, match="env: file has 'pass', requested 'turn'"):
        ensure_driving_demos(path, env="turn", **options)


def test_traffic_records_one_mode_among_cars(tmp_path, capsys):
    out = tmp_path / "traffic.mcap"
    argv = ["--env", "traffic", "--episodes-per-mode", "1", "--horizon", "30", *FRAME]
    assert (
        record_main([*argv, "--config", '{"scenario": {"vehicles_count": 8}}', "--out", str(out)])
        == 0
    )
    demos = load_demos(out)
    assert demos.shape[0] == 30 and demos["mode"].unique().tolist() == [0]
    task = load_task(_env_config("traffic", horizon=30))
    episodes = demos.unsqueeze(0)
    metrics = task.mode_metrics(episodes, episodes["mode"][:, 0], 1)
    assert metrics["crash_rate"] == 0.0 and metrics["mean_distance"] > 50
    _assert_the_viewer_shows_frames(out, tmp_path / "traffic.png")


def test_turn_records_and_shows_in_the_viewer(tmp_path, capsys):
    out = tmp_path / "turn.mcap"
    short = json.dumps({"scenario": {"straight": 20.0}, "expert": {"switch_s": [5.0, 10.0]}})
    argv = ["--env", "turn", "--episodes-per-mode", "1", "--horizon", "40", *FRAME]
    assert record_main([*argv, "--config", short, "--out", str(out)]) == 0
    assert "2 episodes, 80 steps" in capsys.readouterr().out
    demos = load_demos(out, keys=["pixels", "mode"])
    assert demos["pixels"].shape == (80, 3, 32, 64) and demos["mode"].unique().tolist() == [0, 1]
    assert float(demos["pixels"].float().mean()) > 50  # real frames, not black
    for episode in (0, 1):
        _assert_the_viewer_shows_frames(out, tmp_path / f"turn{episode}.png", episode=episode)


def test_distance_is_measured_until_the_first_crash_and_logged_per_batch():
    """Table 2's metric: x travelled in each env's first episode, until it ends (a crash or
    off the road) or the horizon; the env that autoresets after its crash does not add the
    distance of its next episode. The same numbers serve the training batches' learning curve."""
    task = load_task(_env_config("traffic", frame={"width": 32, "height": 16}, horizon=30))
    env = task.make_env(batch_size=2, seed=0, latent=make_latent({"dim": 1}, seed=0))
    # env 0 straight ahead, env 1 full steering to the left: off the road within 30 steps
    steer = torch.tensor([[0.0, 0.0], [0.0, -1.0]])
    rollout = env.rollout(30, lambda td: td.set("action", steer), break_when_any_done=False)
    rollout.set("code_index", rollout["latent"].argmax(-1))
    ends = rollout["next", "done"][..., 0]
    assert not ends[0, :-1].any() and ends[1].any()
    first_end = int(ends[1].long().argmax())
    x = driving.EGO_FIELDS.index("x")
    expected = [
        float(rollout["next", "ego"][0, -1, x] - rollout["ego"][0, 0, x]),
        float(rollout["next", "ego"][1, first_end, x] - rollout["ego"][1, 0, x]),
    ]
    metrics = task.mode_metrics(rollout, rollout["code_index"][:, 0], 1)
    assert metrics["distances"] == pytest.approx(expected, abs=0.01)
    assert metrics["crash_rate"] == 0.5 and expected[0] > 60 > expected[1] > 0
    assert metrics["mean_distance"] == pytest.approx(np.mean(expected), abs=1e-4)
    assert metrics["median_distance"] == pytest.approx(np.median(expected), abs=1e-4)
    assert metrics["std_distance"] == pytest.approx(np.std(expected), abs=1e-4)
    batch = task.rollout_metrics(rollout)
    assert batch == {k: metrics[k] for k in batch}
    assert set(batch) == {"crash_rate", "mean_distance", "median_distance", "std_distance"}

"""HumanRecorder, headless: scripted key presses go through pygame's event queue.

The window uses SDL's ``offscreen`` video driver (set here only, and restored after each test):
these tests check what is recorded, not what the window shows.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

pygame = pytest.importorskip("pygame")
gym = pytest.importorskip("gymnasium")
pytest.importorskip("highway_env")

from torchrl.envs import GymWrapper  # noqa: E402

from infogail_trl.data import demo_info, load_demos, read_demo_metadata  # noqa: E402
from infogail_trl.recording import DriverInput, HumanRecorder, Ramp, record_human  # noqa: E402

K = pygame
STEER = Ramp(rise=0.25, fall=0.5, target=0.75)
ACCEL = Ramp(rise=0.5, fall=0.25, target=0.5)
STEPS = 10


@pytest.fixture(autouse=True)
def _offscreen_video(monkeypatch):
    """A window without a display; the previous video set-up is restored afterwards."""
    pygame.display.quit()
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    yield
    pygame.display.quit()


def make_env(**config):
    cfg = {
        "action": {"type": "ContinuousAction"},
        "observation": {"type": "Kinematics", "vehicles_count": 3},
        "lanes_count": 3,
        "vehicles_count": 2,
        "duration": 40,
        "policy_frequency": 10,
        "simulation_frequency": 10,
        "screen_width": 160,
        "screen_height": 80,
    }
    cfg.update(config)
    return GymWrapper(gym.make("highway-fast-v0", render_mode="rgb_array", config=cfg))


def down(key):
    return pygame.event.Event(pygame.KEYDOWN, key=key)


def up(key):
    return pygame.event.Event(pygame.KEYUP, key=key)


class QueueScript:
    """An event source: at its n-th call it posts script[n] to pygame's queue, then reads it."""

    def __init__(self, script):
        self.script = list(script)
        self.calls = 0
        self._get = pygame.event.get  # the real one, also when this script replaces it

    def __call__(self):
        frame = (
            self.script[self.calls]
            if self.calls < len(self.script)
            else [pygame.event.Event(pygame.QUIT)]
        )
        self.calls += 1
        for event in frame:
            pygame.event.post(event)
        return self._get()


def drive(events_at: dict[int, list], steps: int = STEPS) -> list[list]:
    """One driving phase: the events of each step's poll."""
    return [events_at.get(t, []) for t in range(steps)]


# step 0: Right down (steer 0.25, 0.5, 0.75, 0.75); step 4: Right up, Up down (steer 0.25, 0, ...;
# accel 0.5, 0.5, ...); step 7: Up up (accel 0.25, 0); step 8: Left down (steer -0.25, -0.5)
DEMO_A = {0: [down(K.K_RIGHT)], 4: [up(K.K_RIGHT), down(K.K_UP)], 7: [up(K.K_UP)], 8: [down(K.K_a)]}
EXPECTED_A = [
    # (acceleration, steering)
    (0.0, 0.25),
    (0.0, 0.5),
    (0.0, 0.75),
    (0.0, 0.75),
    (0.5, 0.25),
    (0.5, 0.0),
    (0.5, 0.0),
    (0.25, 0.0),
    (0.0, -0.25),
    (0.0, -0.5),
]
DEMO_B = {0: [up(K.K_a), down(K.K_LEFT)], 9: [up(K.K_LEFT)]}
DEMO_C = {0: [down(K.K_DOWN)], 3: [up(K.K_DOWN)]}
EXPECTED_C = [(-0.5, 0.0)] * 3 + [(-0.25, 0.0), (0.0, 0.0)] + [(0.0, 0.0)] * 5


def spy_applied(monkeypatch):
    """Record every action highway-env's ContinuousAction really applies to the ego vehicle."""
    from highway_env.envs.common.action import ContinuousAction

    applied = []
    original = ContinuousAction.act

    def act(self, action):
        applied.append(np.array(action, dtype=np.float32).copy())
        return original(self, action)

    monkeypatch.setattr(ContinuousAction, "act", act)
    return applied


def test_recorded_actions_are_the_applied_ones_and_discards_are_absent(tmp_path, monkeypatch):
    env = make_env()
    applied = spy_applied(monkeypatch)
    script = QueueScript(
        [[down(K.K_2)], *drive(DEMO_A), [down(K.K_RETURN)]]  # mode 2 (label 1), drive, keep
        + [[down(K.K_1)], *drive(DEMO_B), [down(K.K_BACKSPACE)]]  # label 0, drive, discard
        + [[down(K.K_1)], *drive(DEMO_C), [down(K.K_k)]]  # label 0, drive, keep
    )
    recorder = HumanRecorder(
        env,
        mode_names=["left", "right"],
        seed=7,
        realtime=False,
        max_steps=STEPS,
        steer=STEER,
        accel=ACCEL,
        countdown_s=0,
        window_width=320,
        events=script,
        gamepad=False,
    )
    path = tmp_path / "human.mcap"
    from infogail_trl.data import DemoWriter

    with DemoWriter(path, metadata={"mode_names": ["left", "right"]}) as writer:
        session = recorder.record(writer, episodes=2)
    assert session.kept == {0: 1, 1: 1} and session.discarded == 1 and not session.quit
    assert script.calls == 3 * (STEPS + 2)  # nothing read after the second kept demo

    demos = load_demos(path)
    assert demos["episode"].unique().tolist() == [0, 2]  # the writer's episode 1 was discarded
    assert demos.batch_size == torch.Size([2 * STEPS])
    first, second = demos[:STEPS], demos[STEPS:]
    # the mode asked is the one stored, per step and in the episode records
    assert first["mode"].tolist() == [1] * STEPS and second["mode"].tolist() == [0] * STEPS
    assert sorted(demo_info(path).modes.items()) == [((0, "left"), 1), ((1, "right"), 1)]
    # the discarded attempt (reset seed 8) is absent
    assert first["episode_seed"].unique().tolist() == [7]
    assert second["episode_seed"].unique().tolist() == [9]
    # recorded actions: the ramped, clipped values of the script ...
    expected = torch.tensor(EXPECTED_A + EXPECTED_C, dtype=torch.float32)
    torch.testing.assert_close(demos["action"], expected, rtol=0, atol=1e-6)
    # ... and exactly what highway-env applied (3 demos of STEPS steps, the discarded included)
    kept_applied = torch.from_numpy(np.stack(applied[:STEPS] + applied[2 * STEPS :]))
    assert len(applied) == 3 * STEPS
    assert torch.equal(demos["action"], kept_applied)
    # a whole rollout step per frame: observations before and after
    assert demos["observation"].shape == (2 * STEPS, 3, 5)
    assert demos["next", "observation"].shape == (2 * STEPS, 3, 5)
    env.close()


def test_record_human_file_metadata_and_quit_keeps_finished_demos(tmp_path):
    script = QueueScript(
        [[down(K.K_KP1)], *drive({0: [down(K.K_w)]}, 6), [down(K.K_SPACE)]]  # keep
        + [[down(K.K_2)], *drive({}, 3), [pygame.event.Event(pygame.QUIT)]]  # window closed
    )
    path, session = record_human(
        "highway-fast-v0",
        tmp_path / "q.mcap",
        episodes=5,
        mode_names=["a", "b"],
        seed=3,
        make_env=make_env,
        realtime=False,
        max_steps=6,
        countdown_s=0,
        window_width=320,
        events=script,
        gamepad=False,
    )
    assert session.quit and session.kept == {0: 1, 1: 0}
    demos = load_demos(path)
    assert demos.batch_size == torch.Size([6]) and demos["mode"].tolist() == [0] * 6
    meta = read_demo_metadata(path)
    assert meta["mode_names"] == ["a", "b"] and meta["expert"]["name"] == "human"
    assert meta["recorder"]["kind"] == "human" and meta["seed"] == 3
    assert meta["expert"]["action_layout"] == ["acceleration", "steering"]
    assert meta["env_config"]["action"]["type"] == "ContinuousAction"
    # default ramp: Up held from step 0
    rise = 0.1
    expected = [min(rise * (t + 1), 0.6) for t in range(6)]
    torch.testing.assert_close(
        demos["action"][:, 0], torch.tensor(expected, dtype=torch.float32), rtol=0, atol=1e-6
    )
    with pytest.raises(FileExistsError, match="exists"):
        record_human("highway-fast-v0", path, episodes=1, mode_names=["a"], make_env=make_env)


def test_a_crashed_or_off_road_demo_is_not_kept(tmp_path, monkeypatch):
    env = make_env(offroad_terminal=True, vehicles_count=0)
    applied = spy_applied(monkeypatch)
    steps = 60
    # steer hard right until the car leaves the road; the review (after the empty frames
    # left) reads K, which would keep a demo that did not fail; then Esc quits
    script = QueueScript(
        [[down(K.K_1)], *drive({0: [down(K.K_RIGHT)]}, steps), [down(K.K_k)], [down(K.K_ESCAPE)]]
    )
    recorder = HumanRecorder(
        env,
        mode_names=["only"],
        realtime=False,
        max_steps=steps,
        steer=Ramp(rise=0.5, fall=0.5, target=1.0),
        countdown_s=0,
        window_width=320,
        events=script,
        gamepad=False,
    )
    from infogail_trl.data import DemoWriter

    with DemoWriter(tmp_path / "c.mcap", metadata={"mode_names": ["only"]}) as writer:
        session = recorder.record(writer, episodes=1)
    assert session.quit and session.kept == {0: 0} and session.discarded == 1
    assert len(applied) < steps  # the episode ended early (off the road) ...
    assert script.calls == steps + 3  # ... and K at the review did not keep it
    assert demo_info(tmp_path / "c.mcap").episodes == 0
    env.close()


def test_driver_input_ramps_cancel_and_gamepad():
    driver = DriverInput(steer=STEER, accel=ACCEL)
    driver.handle_event(down(K.K_LEFT))
    driver.handle_event(down(K.K_RIGHT))  # both: cancel
    assert driver.step() == (0.0, 0.0)
    driver.handle_event(up(K.K_RIGHT))
    assert driver.step() == (0.0, -0.25)
    driver.handle_event(up(K.K_LEFT))
    driver.handle_event(down(K.K_RIGHT))  # reversal: back towards 0 at the fall rate first
    assert driver.step() == (0.0, 0.25)

    class Pad:
        def __init__(self, axes):
            self.axes = axes

        def get_axis(self, i):
            return self.axes[i]

    driver = DriverInput(steer=STEER, accel=ACCEL, joystick=Pad([0.05, -1.0]), deadzone=0.1)
    assert driver.targets() == (0.5, 0.0)  # stick up = faster; steering inside the deadzone
    driver.joystick.axes = [-1.0, 0.5]
    assert driver.targets() == (-0.25, -0.75)
    driver.handle_event(down(K.K_UP))  # a key held: the keyboard wins
    assert driver.targets() == (0.5, 0.0)


def test_errors_name_what_was_expected(tmp_path):
    with pytest.raises(ValueError, match="mode_names is required"):
        record_human("highway-fast-v0", tmp_path / "x.mcap", episodes=1)
    discrete = GymWrapper(gym.make("highway-fast-v0", render_mode="rgb_array"))
    with pytest.raises(TypeError, match="ContinuousAction"):
        HumanRecorder(discrete, mode_names=["a"])
    discrete.close()
    manual = make_env(manual_control=True)
    with pytest.raises(ValueError, match="manual_control=False"):
        HumanRecorder(manual, mode_names=["a"])
    manual.close()
    assert os.environ["SDL_VIDEODRIVER"] == "offscreen"


def test_pass_scenario_file_has_the_expert_files_keys(tmp_path):
    pytest.importorskip("infogail_trl.tasks.driving")
    steps = 8
    script = QueueScript([[down(K.K_2)], *drive({0: [down(K.K_LEFT)], 5: [up(K.K_LEFT)]}, steps)])
    script.script.append([down(K.K_RETURN)])
    path, session = record_human(
        "pass",
        tmp_path / "pass.mcap",
        episodes=1,
        seed=11,
        horizon=steps,
        width=64,
        height=32,
        realtime=False,
        countdown_s=0,
        window_width=320,
        events=script,
        gamepad=False,
    )
    assert session.kept == {0: 0, 1: 1}
    keys = ["pixels", "pixels_small", "aux", "ego", "action", "mode"]
    demos = load_demos(path, keys=keys)
    assert demos["pixels"].shape == (steps, 3, 32, 64) and demos["pixels"].dtype == torch.uint8
    assert demos["pixels_small"].shape == (steps, 3, 50, 50)
    assert float(demos["pixels"].float().mean()) > 50  # a real frame, not black
    assert demos["mode"].tolist() == [1] * steps
    meta = read_demo_metadata(path)
    assert meta["mode_names"] == ["left", "right"] and meta["env_id"] == "pass"
    assert meta["env_config"]["gym_id"] == "infogail_trl/Pass-v0"
    # the task's aux holds the previous applied action: the recorded one
    action = demos["action"]
    torch.testing.assert_close(demos["aux"][1:, 1:3], action[:-1], rtol=0, atol=1e-6)
    torch.testing.assert_close(
        action[:, 1],
        torch.tensor([-0.05 * (t + 1) for t in range(5)] + [-0.1, 0.0, 0.0]),
        rtol=0,
        atol=1e-6,
    )


def test_cli_options_and_a_session_quit_at_once(tmp_path):
    pytest.importorskip("infogail_trl.tasks.driving")
    from infogail_trl.recording import record_human_with_options

    options = {
        "episodes_per_mode": 3,
        "horizon": 4,
        "seed": 5,
        "width": 64,
        "height": 32,
        "small_size": 50,
        "config": '{"scenario": {"lead_speed": [15.0, 15.0]}}',
    }
    path, session = record_human_with_options(
        "pass",
        tmp_path / "none.mcap",
        options,
        realtime=False,
        countdown_s=0,
        window_width=320,
        events=QueueScript([[down(K.K_ESCAPE)]]),
        gamepad=False,
    )
    assert session.quit and session.total_kept == 0
    assert demo_info(path).episodes == 0
    meta = read_demo_metadata(path)
    assert (
        meta["recorder"]["config"]["episodes"] == 6 and meta["recorder"]["config"]["horizon"] == 4
    )
    assert meta["env_config"]["config"]["lead_speed"] == [15.0, 15.0]
    with pytest.raises(TypeError, match="unknown option"):
        record_human_with_options("pass", tmp_path / "x.mcap", {"speed": 1.0})
    with pytest.raises(ValueError, match="labels='intended'.*executed actions only"):
        record_human_with_options("pass", tmp_path / "x.mcap", {"labels": "intended"})


class NoWaitClock:
    """Stands in for ``pygame.time.Clock``: records the frame rate asked for, never waits."""

    rates: list = []

    def tick(self, fps=0):
        self.rates.append(fps)
        return 0


def test_infogail_record_human_cli_headless(tmp_path, monkeypatch, capsys):
    """``infogail-record --env pass --human``, the command itself, driven by injected key events
    through pygame's event queue: the mode prompt, driving, keep and discard."""
    pytest.importorskip("infogail_trl.tasks.driving")
    from infogail_trl.cli.record import main as record_main

    steps, countdown = 8, 15  # the CLI's 1.5 s countdown at 10 Hz
    wait = [[]] * countdown
    script = QueueScript(
        # prompt: 5 is no mode (2 modes), then 2 = "right"; drive right-steering; Enter keeps
        [[down(K.K_5)], [down(K.K_2)], *wait]
        + [*drive({0: [down(K.K_RIGHT)], 3: [up(K.K_RIGHT)]}, steps), [down(K.K_RETURN)]]
        # 1 = "left", full throttle; Backspace discards
        + [[down(K.K_1)], *wait, *drive({0: [down(K.K_UP)]}, steps), [down(K.K_BACKSPACE)]]
        # keypad 1 = "left", left-steering; K keeps: 2 kept = 1 per mode, the session ends
        + [[up(K.K_UP), down(K.K_KP1)], *wait, *drive({1: [down(K.K_LEFT)]}, steps)]
        + [[down(K.K_k)]]
    )
    monkeypatch.setattr(pygame.event, "get", script)
    NoWaitClock.rates = []
    monkeypatch.setattr(pygame.time, "Clock", NoWaitClock)
    applied = spy_applied(monkeypatch)
    out = tmp_path / "me_pass.mcap"
    argv = ["--env", "pass", "--human", "--out", str(out), "--episodes-per-mode", "1"]
    argv += ["--horizon", str(steps), "--width", "64", "--height", "32", "--seed", "5"]
    assert record_main(argv) == 0
    assert "2 episodes, 16 steps" in capsys.readouterr().out
    assert script.calls == len(script.script)  # every scripted frame read, nothing after
    assert set(NoWaitClock.rates) == {10.0}  # real time: the scenario's 10 Hz

    # the file loads, in the scripted experts' layout; the modes are the ones chosen
    demos = load_demos(out)
    assert demos["pixels"].shape == (2 * steps, 3, 32, 64) and demos["pixels"].dtype == torch.uint8
    assert float(demos["pixels"].float().mean()) > 50  # real frames
    assert demos["mode"].tolist() == [1] * steps + [0] * steps
    assert sorted(demo_info(out).modes.items()) == [((0, "left"), 1), ((1, "right"), 1)]
    # the discarded demonstration (the second attempt, reset seed 6) is absent
    assert demos["episode_seed"].unique().tolist() == [5, 7]
    assert demos["episode"].unique().tolist() == [0, 2]
    # the recorded actions are the ones highway-env applied (the discarded attempt's in between)
    assert len(applied) == 3 * steps
    kept = torch.from_numpy(np.stack(applied[:steps] + applied[2 * steps :]))
    assert torch.equal(demos["action"], kept)
    steer = demos["action"][:, 1]  # default ramp: 0.05 per step towards +-0.5, falls 0.15
    torch.testing.assert_close(
        steer[:steps], torch.tensor([0.05, 0.1, 0.15, 0.0, 0.0, 0.0, 0.0, 0.0]), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(steer[steps + 1 : steps + 4], torch.tensor([-0.05, -0.1, -0.15]))
    assert torch.all(demos["action"][steps:, 0] == 0)  # throttle released before the third
    # ... and what the env's aux saw as the previous action
    torch.testing.assert_close(demos["aux"][1:steps, 1:3], demos["action"][: steps - 1])
    meta = read_demo_metadata(out)
    assert meta["recorder"]["kind"] == "human" and meta["expert"]["fps"] == 10.0

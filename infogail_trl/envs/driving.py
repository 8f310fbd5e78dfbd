"""Driving scenarios on highway-env 1.12.1 (paper, sections 4.2-4.5): pass, turn and traffic.

Each scenario is a highway-env env with continuous ``[acceleration, steering]`` actions in
``[-1, 1]^2`` (steering mapped to +-pi/8 rad: the default +-pi/4 is far too large at 25 m/s),
10 Hz (one simulation step per action), and a dict observation from :class:`PixelsAuxObservation`:

- ``pixels``: the top-down RGB frame, ``uint8 [3, H, W]`` channels first, as torch and the
  demonstration files hold it (rendered offscreen; 110 x 200 by default, the paper's crop size;
  ``config={"observation": {"layout": "HWC"}}`` gives gymnasium's ``[H, W, 3]``);
- ``aux``: ``float32 [6]``: speed / ``speed_scale``, the applied actions at t-1 and t-2, and the
  crash flag (the paper's "damage");
- ``ego``: ``float32 [8]`` for evaluation only (never a network input): ego x, y, heading,
  speed, lane id, lateral offset in its lane, and the first other car's dx, dy.

A crash or leaving the road terminates; an episode is truncated after ``duration`` seconds
(counted in steps, so 10 s is exactly 100 steps). ``reset(seed=s)`` reproduces an episode.

- :class:`PassEnv` (``infogail_trl/Pass-v0``): 3 straight lanes, one slower car ahead in the
  middle lane; lane 0 is the left lane (-y, the top of the frame).
- :class:`TurnEnv` (``infogail_trl/Turn-v0``): a 2-lane road, straight -> 90 deg left curve
  -> straight; lane 0 is the inner lane everywhere.
- :class:`TrafficEnv` (``infogail_trl/Traffic-v0``): 4 lanes with IDM/MOBIL traffic, 50 s.

Do not set ``SDL_VIDEODRIVER=dummy``: highway-env then draws nothing (black frames).

Example:
    >>> import gymnasium as gym
    >>> import infogail_trl.envs  # registers the ids
    >>> env = gym.make("infogail_trl/Pass-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs["pixels"].shape, obs["pixels"].dtype.name, obs["aux"].shape
    ((3, 110, 200), 'uint8', (6,))
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample() * 0)
    >>> bool(obs["pixels"].mean() > 50), terminated
    (True, False)
"""

from __future__ import annotations

import os
from typing import Any

# highway-env draws with pygame, whose SDL_Init turns SIGINT and SIGTERM into a quit event that
# nothing reads: a process that has rendered a frame then ignores `kill` (measured: alive 3 s after
# SIGTERM, gone with this hint). Keep the default signal handling unless the user asked otherwise.
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

import gymnasium as gym
import numpy as np
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.graphics import EnvViewer
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.racetrack_env import RacetrackEnv
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from infogail_trl.envs.gym_circles import DRIVING_GYM_IDS, register_envs

__all__ = [
    "AUX_DIM",
    "EGO_DIM",
    "EGO_FIELDS",
    "GYM_IDS",
    "PIXEL_LAYOUTS",
    "STEERING_RANGE",
    "PassEnv",
    "PixelsAuxObservation",
    "TrafficEnv",
    "TurnEnv",
    "register_driving_envs",
]

#: Steering range of every scenario [rad]: the normalised action 1.0 is pi/8.
STEERING_RANGE = float(np.pi / 8)
#: ``aux`` = [speed / speed_scale, acc(t-1), steer(t-1), acc(t-2), steer(t-2), crashed].
AUX_DIM = 6
#: Fields of the evaluation-only ``ego`` vector (torchrl would rename a key ``state``).
EGO_FIELDS = ("x", "y", "heading", "speed", "lane", "lateral", "other_dx", "other_dy")
EGO_DIM = len(EGO_FIELDS)
#: Registered gymnasium ids, by scenario name.
GYM_IDS = dict(DRIVING_GYM_IDS)
#: ``pixels`` layouts of :class:`PixelsAuxObservation`: ``[3, H, W]`` or ``[H, W, 3]``.
PIXEL_LAYOUTS = ("CHW", "HWC")

_ACTION = {
    "type": "ContinuousAction",
    "acceleration_range": [-5.0, 5.0],
    "steering_range": [-STEERING_RANGE, STEERING_RANGE],
    "longitudinal": True,
    "lateral": True,
    "dynamical": False,
    "clip": True,
}
_OBSERVATION = {
    "type": "PixelsAux",
    "width": 200,
    "height": 110,
    "layout": "CHW",
    "scaling": None,  # None: the env's "scaling"
    "speed_scale": 30.0,
}
_COMMON = {
    "observation": _OBSERVATION,
    "simulation_frequency": 10,
    "policy_frequency": 10,
    "duration": 10.0,
    "screen_width": 200,
    "screen_height": 110,
    "centering_position": [0.3, 0.5],
    "offroad_terminal": True,
}


class PixelsAuxObservation(ObservationType):
    """``{"pixels": uint8 [3, H, W], "aux": float32 [6], "ego": float32 [8]}`` of the ego.

    The frame comes from this observation's own offscreen viewer (highway-env's
    ``GrayscaleObservation`` without the grey conversion), centred on the ego. ``aux`` holds the
    actions the env actually applied (``action_type.last_action``, clipped to [-1, 1]), so it is
    right under manual control too.

    Channels first is the default because it is also the cheaper copy: pygame's pixel array is
    ``[W, H, 3]``, and copying it out as a contiguous ``[3, H, W]`` frame takes about a fifth
    of the time of a contiguous ``[H, W, 3]`` one (110x200: 31 against 158 us in
    ``bench/driving.py``).

    Args:
        env: the highway-env env.
        width, height: frame size in pixels.
        layout: ``"CHW"`` (``pixels`` ``[3, H, W]``) or ``"HWC"`` (``[H, W, 3]``).
        scaling: pixels per metre (``None``: the env's ``scaling``).
        centering_position: where the ego sits in the frame, as fractions (``None``: the env's).
        speed_scale: ``aux[0]`` is speed / this [m/s].
    """

    def __init__(
        self,
        env: Any,
        *,
        width: int = 200,
        height: int = 110,
        layout: str = "CHW",
        scaling: float | None = None,
        centering_position: list[float] | None = None,
        speed_scale: float = 30.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(env)
        if int(width) < 8 or int(height) < 8:
            raise ValueError(
                f"PixelsAuxObservation: width and height must be >= 8, got {width}x{height}"
            )
        if layout not in PIXEL_LAYOUTS:
            raise ValueError(
                f"PixelsAuxObservation: config['observation']['layout'] must be one of "
                f"{PIXEL_LAYOUTS}, got {layout!r}"
            )
        if speed_scale <= 0:
            raise ValueError(f"PixelsAuxObservation: speed_scale must be > 0, got {speed_scale}")
        self.width, self.height, self.speed_scale = int(width), int(height), float(speed_scale)
        self.layout = layout
        viewer_config = env.config.copy()
        viewer_config.update(
            offscreen_rendering=True,
            screen_width=self.width,
            screen_height=self.height,
            scaling=scaling or viewer_config["scaling"],
            centering_position=centering_position or viewer_config["centering_position"],
        )
        self.viewer = EnvViewer(env, config=viewer_config)
        self._history = np.zeros((2, 2), dtype=np.float32)  # applied actions at t-1, t-2
        self._seen_steps = -1

    def space(self) -> gym.spaces.Dict:
        shape = (self.height, self.width)
        shape = (3, *shape) if self.layout == "CHW" else (*shape, 3)
        return gym.spaces.Dict(
            {
                "pixels": gym.spaces.Box(0, 255, shape, np.uint8),
                "aux": gym.spaces.Box(-np.inf, np.inf, (AUX_DIM,), np.float32),
                "ego": gym.spaces.Box(-np.inf, np.inf, (EGO_DIM,), np.float32),
            }
        )

    def observe(self) -> dict[str, np.ndarray]:
        env, vehicle = self.env, self.observer_vehicle
        if env.steps == 0:
            self._history[:] = 0.0
        elif env.steps != self._seen_steps:
            applied = np.clip(np.asarray(env.action_type.last_action, np.float32), -1, 1)
            self._history = np.stack([applied.reshape(2), self._history[0]])
        self._seen_steps = env.steps
        self.viewer.observer_vehicle = vehicle
        self.viewer.display()
        image = self.viewer.get_image()[..., :3]  # [H, W, 3], a view of pygame's [W, H, 3]
        if self.layout == "CHW":
            image = image.transpose(2, 0, 1)
        pixels = np.ascontiguousarray(image, dtype=np.uint8)
        aux = np.concatenate(
            [
                [vehicle.speed / self.speed_scale],
                self._history.reshape(-1),
                [float(vehicle.crashed)],
            ]
        ).astype(np.float32)
        return {"pixels": pixels, "aux": aux, "ego": _ego(env, vehicle)}


def _ego(env: Any, vehicle: Any) -> np.ndarray:
    """The evaluation-only ``ego`` vector (see :data:`EGO_FIELDS`)."""
    lane = env.road.network.get_lane(vehicle.lane_index)
    _, lateral = lane.local_coordinates(vehicle.position)
    others = [v for v in env.road.vehicles if v is not vehicle]
    other = (others[0].position - vehicle.position) if others else np.zeros(2)
    return np.array(
        [
            *vehicle.position,
            vehicle.heading,
            vehicle.speed,
            vehicle.lane_index[2],
            lateral,
            *other,
        ],
        dtype=np.float32,
    )


class _DrivingMixin:
    """Shared by the scenarios: the pixels/aux observation, step-count truncation, seeding."""

    def configure(self, config: dict | None) -> None:
        # ``observation`` and ``action`` are merged key by key (highway-env replaces them), so
        # ``config={"observation": {"width": 64}}`` keeps the other observation settings.
        config = dict(config or {})
        for key in ("observation", "action"):
            if key in config and key in self.config:
                if not isinstance(config[key], dict):
                    raise TypeError(
                        f"{type(self).__name__}: config[{key!r}] must be a dict, "
                        f"got {config[key]!r}"
                    )
                config[key] = {**self.config[key], **config[key]}
        super().configure(config)

    def define_spaces(self) -> None:
        # The observation (and its pygame viewer) is built once per observation config, not at
        # every reset as highway-env's observation_factory would.
        obs_config = dict(self.config["observation"])
        if obs_config.pop("type", "PixelsAux") != "PixelsAux":
            raise ValueError(
                f"{type(self).__name__}: config['observation']['type'] must be 'PixelsAux', got "
                f"{self.config['observation'].get('type')!r}"
            )
        if getattr(self, "_obs_config", None) != obs_config:
            self.observation_type = PixelsAuxObservation(self, **obs_config)
            self._obs_config = obs_config
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    @property
    def max_steps(self) -> int:
        """Steps per episode: ``duration * policy_frequency``."""
        return int(round(self.config["duration"] * self.config["policy_frequency"]))

    def _is_truncated(self) -> bool:
        freq = self.config["simulation_frequency"] // self.config["policy_frequency"]
        return self.steps >= self.max_steps * freq

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed or not self.vehicle.on_road)

    def _uniform(self, name: str) -> float:
        low, high = self.config[name]
        return float(self.np_random.uniform(low, high))


class PassEnv(_DrivingMixin, HighwayEnv):
    """Pass a slower car: 3 straight lanes (lane 0 = left), one IDM car ahead in the middle lane.

    Per episode (from the env's seed): ego speed ``ego_speed``, gap to the lead ``lead_gap`` [m]
    and lead speed ``lead_speed`` [m/s], each uniform in its range; the lead keeps its lane.

    Example:
        >>> env = PassEnv(config={"observation": {"width": 64, "height": 32}})
        >>> obs, _ = env.reset(seed=1)
        >>> obs["pixels"].shape, round(float(obs["ego"][-2]), 1) > 20  # lead ahead
        ((3, 32, 64), True)
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                **_COMMON,
                "action": {**_ACTION, "speed_range": [0.0, 35.0]},
                "lanes_count": 3,
                "vehicles_count": 0,
                "scaling": 4.0,
                "ego_speed": [24.0, 27.0],
                "lead_gap": [25.0, 40.0],
                "lead_speed": [14.0, 18.0],
            }
        )
        return config

    def _create_road(self) -> None:
        self.road = Road(
            network=RoadNetwork.straight_road_network(self.config["lanes_count"], speed_limit=30),
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
        )

    def _create_vehicles(self) -> None:
        lane = self.road.network.get_lane(("0", "1", 1))
        ego = self.action_type.vehicle_class(
            self.road, lane.position(20.0, 0.0), lane.heading_at(20.0), self._uniform("ego_speed")
        )
        self.controlled_vehicles = [ego]
        self.road.vehicles.append(ego)
        gap, speed = self._uniform("lead_gap"), self._uniform("lead_speed")
        lead = IDMVehicle(
            self.road,
            lane.position(20.0 + gap, 0.0),
            lane.heading_at(20.0 + gap),
            speed,
            target_lane_index=("0", "1", 1),
            target_speed=speed,
            enable_lane_change=False,
        )
        self.road.vehicles.append(lead)


class TurnEnv(_DrivingMixin, RacetrackEnv):
    """Take a 90 deg curve on a 2-lane road: lane 0 is the inner lane on the whole road.

    The road: a straight of ``straight`` m, a left curve of radius ``radius`` (inner lane) and a
    straight exit of ``2 * straight`` m; ``lane_width`` m lanes. The ego starts in a random lane
    at ``start_s`` m with speed ``ego_speed`` (uniform ranges, from the env's seed).

    Example:
        >>> env = TurnEnv(config={"observation": {"width": 64, "height": 32}})
        >>> obs, _ = env.reset(seed=0)
        >>> obs["pixels"].shape, int(obs["ego"][4]) in (0, 1)
        ((3, 32, 64), True)
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                **_COMMON,
                "action": {**_ACTION, "speed_range": [0.0, 25.0]},
                "other_vehicles": 0,
                "terminate_off_road": True,
                "scaling": 3.0,
                "radius": 30.0,
                "lane_width": 5.0,
                "straight": 60.0,
                "start_s": [5.0, 15.0],
                "ego_speed": [11.0, 13.0],
            }
        )
        return config

    def _make_road(self) -> None:
        net = RoadNetwork()
        w, r, length = self.config["lane_width"], self.config["radius"], self.config["straight"]
        c, s, n = LineType.CONTINUOUS, LineType.STRIPED, LineType.NONE
        for i, lines in enumerate([(c, s), (n, c)]):
            net.add_lane(
                "a", "b", StraightLane([0, i * w], [length, i * w], line_types=lines, width=w)
            )
            net.add_lane(
                "b",
                "c",
                CircularLane(
                    [length, -r],
                    r + i * w,
                    np.deg2rad(90),
                    np.deg2rad(0),
                    clockwise=False,
                    width=w,
                    line_types=lines,
                ),
            )
            x = length + r + i * w
            net.add_lane(
                "c", "d", StraightLane([x, -r], [x, -r - 2 * length], line_types=lines, width=w)
            )
        self.road = Road(
            network=net, np_random=self.np_random, record_history=self.config["show_trajectories"]
        )

    def _make_vehicles(self) -> None:
        lane = self.road.network.get_lane(("a", "b", int(self.np_random.integers(2))))
        s0 = self._uniform("start_s")
        ego = self.action_type.vehicle_class(
            self.road, lane.position(s0, 0.0), lane.heading_at(s0), self._uniform("ego_speed")
        )
        self.controlled_vehicles = [ego]
        self.road.vehicles.append(ego)


class TrafficEnv(_DrivingMixin, HighwayEnv):
    """Long-horizon driving (Table 2): 4 lanes, ``vehicles_count`` IDM/MOBIL cars, 50 s.

    Its reward (the paper's reward augmentation "drive faster", section 4.5) is the ego's speed
    *along its lane*, ``speed * cos(heading - lane heading) / lane_speed_scale``: negative when
    driving backwards and not paid for speed across the road (a reward on ``|v|`` teaches
    spinning). Paid for every step, the last one included; the episode ends on a crash or off
    the road, so it also pays for staying alive.

    Example:
        >>> env = TrafficEnv(config={"observation": {"width": 64, "height": 32},
        ...                          "vehicles_count": 5, "duration": 1.0})
        >>> obs, _ = env.reset(seed=0)
        >>> obs["aux"].shape, env.unwrapped.max_steps
        ((6,), 10)
        >>> _, reward, *_ = env.step([0.0, 0.0])
        >>> round(reward, 2) == round(env.unwrapped.vehicle.speed / 30.0, 2)  # straight ahead
        True
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                **_COMMON,
                "action": {**_ACTION, "speed_range": [0.0, 35.0]},
                "lanes_count": 4,
                "vehicles_count": 20,
                "vehicles_density": 1.0,
                "duration": 50.0,
                "scaling": 4.0,
                "lane_speed_scale": 30.0,
            }
        )
        return config

    def lane_speed(self) -> float:
        """The ego's speed along the lane it is in [m/s] (backwards: negative)."""
        vehicle = self.vehicle
        lane = self.road.network.get_lane(vehicle.lane_index)
        s, _ = lane.local_coordinates(vehicle.position)
        return float(vehicle.speed * np.cos(vehicle.heading - lane.heading_at(s)))

    def _rewards(self, action: Any) -> dict[str, float]:
        return {"lane_speed": self.lane_speed() / float(self.config["lane_speed_scale"])}

    def _reward(self, action: Any) -> float:
        return self._rewards(action)["lane_speed"]


def register_driving_envs() -> None:
    """Register ``infogail_trl/Pass-v0``, ``Turn-v0`` and ``Traffic-v0`` (idempotent).

    ``gym.make(id, config={...})`` overrides the scenario's default config (``observation``
    and ``action`` key by key). The package's ``gymnasium.envs`` entry point does this already.
    """
    register_envs()

"""Scripted stochastic driving experts (pass, turn), continuous ``[acceleration, steering]``.

Each demonstration draws its own parameters (when to pull out, lateral bias, target speed,
...) and the actions carry correlated Ornstein-Uhlenbeck noise, so the modes overlap the way
human drivers' do. The mode label is for evaluation only. The experts act on the unwrapped
highway-env env (:mod:`infogail_trl.envs.driving`), reading the ego and the road like a driver
who sees the scene; the steering is highway-env's own lane-following controller
(``ControlledVehicle.steering_control``) towards a lateral offset.

Outcome checks (:func:`pass_side`, :func:`turn_lane`) read the evaluation-only ``ego`` vector
of a whole episode, so they score the expert's demonstrations and a policy's rollouts alike.

Example:
    >>> from infogail_trl.envs.driving import PassEnv
    >>> from infogail_trl.experts.driving import PassExpert, run_expert_episode
    >>> env = PassEnv(config={"observation": {"width": 32, "height": 16}})
    >>> result = run_expert_episode(env, PassExpert(mode=0, seed=0), seed=0)
    >>> result.success, result.mode_followed, result.steps
    (True, 0, 100)
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from highway_env import utils

from infogail_trl.envs.driving import EGO_FIELDS, STEERING_RANGE

__all__ = [
    "DrivingExpert",
    "EpisodeResult",
    "OUNoise",
    "PassExpert",
    "TrafficExpert",
    "TurnExpert",
    "expert_rollouts",
    "make_driving_expert",
    "measure_expert_success",
    "pass_side",
    "run_expert_episode",
    "track_lateral",
    "turn_lane",
]

_ACC_MAX = 5.0  # [m/s^2]: the normalised acceleration 1.0 (the envs' acceleration_range)
_X, _Y, _LANE = EGO_FIELDS.index("x"), EGO_FIELDS.index("y"), EGO_FIELDS.index("lane")
_DX, _DY = EGO_FIELDS.index("other_dx"), EGO_FIELDS.index("other_dy")


class OUNoise:
    """Ornstein-Uhlenbeck noise per action dimension: ``x += -theta x + sigma N(0, 1)``.

    Example:
        >>> import numpy as np
        >>> noise = OUNoise(theta=0.3, sigma=[0.06, 0.08], rng=np.random.default_rng(0))
        >>> noise.sample().shape
        (2,)
    """

    def __init__(
        self, *, theta: float, sigma: float | list[float], rng: np.random.Generator
    ) -> None:
        if not 0 < theta <= 1:
            raise ValueError(f"OUNoise: theta must be in (0, 1], got {theta}")
        self.theta, self.sigma, self.rng = float(theta), np.asarray(sigma, np.float64), rng
        if (self.sigma < 0).any():
            raise ValueError(f"OUNoise: sigma must be >= 0, got {sigma}")
        self.state = np.zeros_like(self.sigma)

    def reset(self) -> None:
        """Start from zero."""
        self.state = np.zeros_like(self.sigma)

    def sample(self) -> np.ndarray:
        """The next noise value."""
        self.state = (1 - self.theta) * self.state + self.sigma * self.rng.standard_normal(
            self.sigma.shape
        )
        return self.state.copy()


def track_lateral(vehicle: Any, lane: Any, y_target: float) -> float:
    """Steering angle [rad] that brings ``vehicle`` to lateral offset ``y_target`` of ``lane``.

    highway-env's ``ControlledVehicle.steering_control`` (lateral P control, heading reference
    with pursuit look-ahead, heading P control, slip angle), with an offset target.
    """
    tau_heading, tau_lateral = 0.2, 0.6
    s, y = lane.local_coordinates(vehicle.position)
    future_heading = lane.heading_at(s + vehicle.speed * 0.5 * tau_heading)
    speed = utils.not_zero(vehicle.speed)
    heading_cmd = np.arcsin(np.clip(-(y - y_target) / tau_lateral / speed, -1, 1))
    heading_ref = future_heading + np.clip(heading_cmd, -np.pi / 4, np.pi / 4)
    rate = utils.wrap_to_pi(heading_ref - vehicle.heading) / tau_heading
    slip = np.arcsin(np.clip(vehicle.LENGTH / 2 / speed * rate, -1, 1))
    return float(np.arctan(2 * np.tan(slip)))


@dataclass
class EpisodeResult:
    """One expert episode: the outcome and, when kept, the per-step data."""

    mode: int
    seed: int
    steps: int
    crashed: bool
    offroad: bool
    mode_followed: int
    success: bool
    params: dict[str, float] = field(default_factory=dict)
    #: x travelled [m] until the episode ended (the paper's rollout distance)
    distance: float = 0.0


class DrivingExpert:
    """A scripted driver for one mode: per-demo random parameters + OU action noise.

    Subclasses set :attr:`MODE_NAMES` and :attr:`RANGES` (each parameter uniform per
    demonstration) and pick, in :meth:`_target`, the acceleration [m/s^2], the lane to drive in
    and the lateral offset in it [m]; the steering follows that lane.

    Args:
        mode: the mode (index into ``MODE_NAMES``).
        seed: seed of the expert's generator (its parameters and noise).
        noise_theta, noise_sigma: OU noise on the normalised ``[acc, steer]`` actions.
        params: overrides of the parameter ranges (``{name: [low, high]}``).
    """

    MODE_NAMES: ClassVar[tuple[str, ...]] = ()
    RANGES: ClassVar[dict[str, tuple[float, float]]] = {}

    def __init__(
        self,
        *,
        mode: int,
        seed: int | None = None,
        noise_theta: float = 0.3,
        noise_sigma: tuple[float, float] = (0.06, 0.08),
        params: Mapping[str, Any] | None = None,
    ) -> None:
        if mode not in range(len(self.MODE_NAMES)):
            raise ValueError(
                f"{type(self).__name__}: mode must be in 0..{len(self.MODE_NAMES) - 1} "
                f"({', '.join(self.MODE_NAMES)}), got {mode!r}"
            )
        self.mode = int(mode)
        self.rng = np.random.default_rng(seed)
        self.ranges = dict(self.RANGES)
        for name, value in dict(params or {}).items():
            if name not in self.RANGES:
                raise ValueError(
                    f"{type(self).__name__}: unknown parameter {name!r}; known: "
                    f"{sorted(self.RANGES)}"
                )
            low, high = (float(v) for v in value)
            if high < low:
                raise ValueError(f"{type(self).__name__}: {name} range [{low}, {high}] is empty")
            self.ranges[name] = (low, high)
        self.noise = OUNoise(theta=noise_theta, sigma=list(noise_sigma), rng=self.rng)
        self.params: dict[str, float] = {}
        #: the last call's action without the noise
        self.intended = np.zeros(2, np.float32)

    def reset(self, env: Any) -> dict[str, float]:
        """Draw this demonstration's parameters (call after ``env.reset``); returns them."""
        self.params = {k: float(self.rng.uniform(lo, hi)) for k, (lo, hi) in self.ranges.items()}
        self.noise.reset()
        self._start(env.unwrapped)
        return dict(self.params)

    def __call__(self, env: Any) -> np.ndarray:
        """The action ``[acc, steer]`` in ``[-1, 1]^2`` (float32) for the env's current state:
        the controller's command plus the OU noise (what the car executes). The command alone
        is kept as :attr:`intended` (the driver's correction, without its imprecision)."""
        env = env.unwrapped
        vehicle = env.vehicle
        acc, lane_id, offset = self._target(env)
        lane = env.road.network.get_lane((*vehicle.lane_index[:2], lane_id))
        steer = track_lateral(vehicle, lane, offset) / STEERING_RANGE
        command = np.array([acc / _ACC_MAX, steer])
        self.intended = np.clip(command, -1.0, 1.0).astype(np.float32)
        return np.clip(command + self.noise.sample(), -1.0, 1.0).astype(np.float32)

    def mode_followed(self, ego: np.ndarray, env: Any) -> int:
        """The mode a whole episode's ``ego`` vectors ``[T, 8]`` followed (-1: none)."""
        raise NotImplementedError

    def _start(self, env: Any) -> None:
        """Per-episode state after the parameters are drawn."""

    def _target(self, env: Any) -> tuple[float, int, float]:
        """(acceleration [m/s^2], target lane id, lateral offset in it [m])."""
        raise NotImplementedError

    @staticmethod
    def _track_speed(vehicle: Any, speed: float) -> float:
        """Acceleration [m/s^2] of a P-controller towards ``speed`` (gain 0.6 /s)."""
        return 0.6 * (speed - vehicle.speed)


class PassExpert(DrivingExpert):
    """Pass the slower car on the left (mode 0, lane 0) or on the right (mode 1, lane 2).

    Per demonstration: pull out when the gap minus 6 m is below ``closing speed x pull_time``
    [s], ride at the mode's lane centre + ``bias`` [m], return to the middle lane once
    ``return_gap`` [m] past the lead, cruise at ``speed`` [m/s] (each uniform in its range).
    ``return_gap`` sets how much of a demonstration the two modes share (following, then back
    in the middle lane): 30-80 m puts a supervised CNN's accuracy on single (frame, aux,
    action) pairs at about 0.90, the paper's 0.908 (``bench/separability.py``, docs/driving.md).

    Example:
        >>> PassExpert(mode=1, seed=0).MODE_NAMES
        ('left', 'right')
    """

    MODE_NAMES = ("left", "right")
    RANGES = {
        "pull_time": (1.2, 2.2),
        "bias": (-0.5, 0.5),
        "return_gap": (30.0, 80.0),
        "speed": (25.0, 29.0),
    }

    def _start(self, env: Any) -> None:
        self._phase = "follow"

    def _target(self, env: Any) -> tuple[float, int, float]:
        vehicle = env.vehicle
        lead = next(v for v in env.road.vehicles if v is not vehicle)
        gap = lead.position[0] - vehicle.position[0]
        closing = vehicle.speed - lead.speed
        p = self.params
        if self._phase == "follow" and gap - 6.0 < max(closing, 0.5) * p["pull_time"]:
            self._phase = "out"
        if self._phase == "out" and -gap > p["return_gap"]:
            self._phase = "back"
        side = -1.0 if self.mode == 0 else 1.0
        width = 4.0
        offset = side * width + p["bias"] if self._phase == "out" else 0.5 * p["bias"]
        return self._track_speed(vehicle, p["speed"]), 1, offset

    def mode_followed(self, ego: np.ndarray, env: Any = None) -> int:
        return pass_side(ego)


class TurnExpert(DrivingExpert):
    """Take the curve in the inner lane (mode 0, lane 0) or the outer lane (mode 1, lane 1).

    Per demonstration: keep the start lane until ``switch_s`` [m] along the straight, then
    drive in the mode's lane at lateral ``bias`` [m] and ``speed`` [m/s].

    Example:
        >>> TurnExpert(mode=0, seed=0).MODE_NAMES
        ('inner', 'outer')
    """

    MODE_NAMES = ("inner", "outer")
    RANGES = {
        "switch_s": (15.0, 45.0),
        "bias": (-0.5, 0.5),
        "speed": (11.0, 14.0),
    }

    def _start(self, env: Any) -> None:
        self._start_lane = int(env.vehicle.lane_index[2])

    def _target(self, env: Any) -> tuple[float, int, float]:
        vehicle, p = env.vehicle, self.params
        on_straight = vehicle.lane_index[:2] == ("a", "b")
        s, _ = env.road.network.get_lane(vehicle.lane_index).local_coordinates(vehicle.position)
        lane = self._start_lane if on_straight and s < p["switch_s"] else self.mode
        return self._track_speed(vehicle, p["speed"]), lane, p["bias"]

    def mode_followed(self, ego: np.ndarray, env: Any) -> int:
        return turn_lane(ego, curve_x=float(env.unwrapped.config["straight"]))


class TrafficExpert(DrivingExpert):
    """Drive far without crashing among IDM/MOBIL cars (one mode, ``"drive"``).

    Car following by IDM (desired ``speed`` [m/s], time headway ``headway`` [s], jam gap 6 m)
    and a lane change, at most every ``change_every`` [s], to the side lane where IDM would
    accelerate most (by at least 0.3 m/s^2 more than here), when its car behind leaves at least
    12 m; lateral ``bias`` [m].

    Example:
        >>> TrafficExpert(mode=0, seed=0).MODE_NAMES
        ('drive',)
    """

    MODE_NAMES = ("drive",)
    RANGES = {
        "speed": (24.0, 30.0),
        "headway": (0.9, 1.4),
        "change_every": (2.0, 4.0),
        "bias": (-0.3, 0.3),
    }
    _A_MAX, _B, _JAM = 3.0, 5.0, 6.0

    def _start(self, env: Any) -> None:
        self._lane = int(env.vehicle.lane_index[2])
        self._since_change = 0.0

    def _gap(self, env: Any, lane_index: tuple) -> tuple[float, float, float, float]:
        """(gap ahead, speed ahead, gap behind, speed behind) in ``lane_index`` [m, m/s]."""
        vehicle = env.vehicle
        front, rear = env.road.neighbour_vehicles(vehicle, lane_index)
        lane = env.road.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        far = (1e3, vehicle.speed)
        ahead = (
            (lane.local_coordinates(front.position)[0] - s - vehicle.LENGTH, front.speed)
            if front is not None
            else far
        )
        behind = (
            (s - lane.local_coordinates(rear.position)[0] - vehicle.LENGTH, rear.speed)
            if rear is not None
            else far
        )
        return (*ahead, *behind)

    def _idm(self, speed: float, gap: float, front_speed: float) -> float:
        p = self.params
        desired = (
            self._JAM
            + speed * p["headway"]
            + speed * (speed - front_speed) / (2 * np.sqrt(self._A_MAX * self._B))
        )
        return self._A_MAX * (
            1 - (speed / p["speed"]) ** 4 - (max(desired, 0) / max(gap, 0.1)) ** 2
        )

    def _target(self, env: Any) -> tuple[float, int, float]:
        vehicle = env.vehicle
        road_from, road_to, _ = vehicle.lane_index
        lanes = len(env.road.network.graph[road_from][road_to])
        self._since_change += 1 / env.config["policy_frequency"]
        here = self._gap(env, (road_from, road_to, self._lane))
        acc = self._idm(vehicle.speed, here[0], here[1])
        if self._since_change >= self.params["change_every"]:
            best, best_acc = self._lane, acc + 0.3  # MOBIL-like incentive threshold
            for lane in (self._lane - 1, self._lane + 1):
                if 0 <= lane < lanes:
                    ahead, ahead_speed, behind, rear_speed = self._gap(
                        env, (road_from, road_to, lane)
                    )
                    side_acc = self._idm(vehicle.speed, ahead, ahead_speed)
                    safe = behind > 12.0 and behind > 2.0 * (rear_speed - vehicle.speed)
                    if safe and ahead > 15.0 and side_acc > best_acc:
                        best, best_acc = lane, side_acc
            if best != self._lane:
                self._lane, self._since_change = best, 0.0
        return acc, self._lane, self.params["bias"]

    def mode_followed(self, ego: np.ndarray, env: Any = None) -> int:
        return 0


def pass_side(ego: np.ndarray, *, alongside: float = 5.0, margin: float = 2.0) -> int:
    """Which side an episode passed the other car on: 0 left, 1 right, -1 not passed.

    Passed: the ego ends ahead of the car, and at every step alongside it (``|dx| <
    alongside`` m) it was at least ``margin`` m to one side, always the same side.

    Example:
        >>> import numpy as np
        >>> ego = np.zeros((3, 8)); ego[:, 6] = [10.0, 0.0, -10.0]; ego[:, 7] = 4.0
        >>> pass_side(ego)  # the car is 4 m to the right (+y): the ego passed on the left
        0
    """
    ego = np.asarray(ego)
    if ego.ndim != 2 or ego.shape[1] != len(EGO_FIELDS):
        raise ValueError(f"pass_side: ego must be [T, {len(EGO_FIELDS)}], got {ego.shape}")
    dx, dy = ego[:, _DX], ego[:, _DY]
    if dx[-1] >= 0:
        return -1
    near = np.abs(dx) < alongside
    if not near.any():  # jumped past within one step: judge by the closest approach
        near = np.abs(dx) == np.abs(dx).min()
    if (dy[near] > margin).all():
        return 0
    if (dy[near] < -margin).all():
        return 1
    return -1


def turn_lane(ego: np.ndarray, *, curve_x: float, share: float = 0.9, min_steps: int = 10) -> int:
    """The lane an episode took through the curve (x >= ``curve_x``): 0 inner, 1 outer, -1.

    A lane counts when it holds at least ``share`` of the (at least ``min_steps``) steps from
    the curve on; an episode that never gets that far followed no lane.

    Example:
        >>> import numpy as np
        >>> ego = np.zeros((20, 8)); ego[:, 0] = np.arange(20) * 5.0; ego[:3, 4] = 1
        >>> turn_lane(ego, curve_x=10.0), turn_lane(ego, curve_x=90.0)
        (0, -1)
    """
    ego = np.asarray(ego)
    if ego.ndim != 2 or ego.shape[1] != len(EGO_FIELDS):
        raise ValueError(f"turn_lane: ego must be [T, {len(EGO_FIELDS)}], got {ego.shape}")
    lanes = ego[ego[:, _X] >= curve_x, _LANE]
    if len(lanes) < min_steps:
        return -1
    for lane in (0, 1):
        if (lanes == lane).mean() >= share:
            return lane
    return -1


_EXPERTS: dict[str, type[DrivingExpert]] = {
    "pass": PassExpert,
    "turn": TurnExpert,
    "traffic": TrafficExpert,
}


def make_driving_expert(scenario: str, *, mode: int, seed: int | None = None, **kwargs: Any):
    """The scripted expert of ``scenario`` (``"pass"`` or ``"turn"``) for one mode.

    Example:
        >>> type(make_driving_expert("turn", mode=1, seed=0)).__name__
        'TurnExpert'
    """
    if scenario not in _EXPERTS:
        raise ValueError(
            f"make_driving_expert: no expert for scenario {scenario!r}; known: {sorted(_EXPERTS)}"
        )
    return _EXPERTS[scenario](mode=mode, seed=seed, **kwargs)


def run_expert_episode(
    env: Any, expert: DrivingExpert, *, seed: int | None, on_step: Any = None
) -> EpisodeResult:
    """Run one episode of ``expert`` in the gymnasium ``env`` from ``env.reset(seed=seed)``
    (``None``: the env's next scenario; the result's ``seed`` is then -1).

    ``on_step(obs, action)``, if given, is called before each step with the observation the
    action was chosen from. Success: no crash, on the road for the whole horizon, and the
    episode followed the expert's mode.

    Example:
        >>> import gymnasium as gym
        >>> from infogail_trl.envs.driving import GYM_IDS
        >>> env = gym.make(GYM_IDS["turn"], config={"observation": {"width": 16, "height": 16},
        ...                                         "duration": 1.0})
        >>> result = run_expert_episode(env, make_driving_expert("turn", mode=0, seed=0), seed=3)
        >>> result.steps, result.seed, result.crashed, result.distance > 5
        (10, 3, False, True)
        >>> env.close()
    """
    obs, _ = env.reset(seed=None if seed is None else int(seed))
    params = expert.reset(env)
    egos, steps, terminated, truncated = [obs["ego"]], 0, False, False
    while not (terminated or truncated):
        action = expert(env)
        if on_step is not None:
            on_step(obs, action)
        obs, _, terminated, truncated, _ = env.step(action)
        egos.append(obs["ego"])
        steps += 1
    vehicle = env.unwrapped.vehicle
    crashed, offroad = bool(vehicle.crashed), not bool(vehicle.on_road)
    followed = expert.mode_followed(np.stack(egos), env)
    return EpisodeResult(
        mode=expert.mode,
        seed=-1 if seed is None else int(seed),
        steps=steps,
        crashed=crashed,
        offroad=offroad,
        mode_followed=followed,
        success=bool(truncated and not terminated and followed == expert.mode),
        params=params,
        distance=float(egos[-1][_X] - egos[0][_X]),
    )


def expert_rollouts(
    scenario: str,
    *,
    env_seeds: Sequence[int],
    mode: int = 0,
    seed: int = 0,
    env_config: Mapping[str, Any] | None = None,
    params: Mapping[str, Any] | None = None,
) -> list[EpisodeResult]:
    """One episode of the scripted expert of ``mode`` per seed ``s`` of ``env_seeds``, on the
    scenario a policy's evaluation drives there (the expert's own draws from ``seed``): the
    expert's row of Table 2. A torchrl env batch seeded with ``s0`` (``set_seed``) resets its
    env ``i`` with seed ``s0 + i``, and the rollout's own reset draws the next scenario; so here
    ``env.reset(seed=s)``, then the episode from the next reset. Each episode's expert is
    seeded from ``(seed, mode, s)``.

    Example:
        >>> rows = expert_rollouts("traffic", env_seeds=[7], env_config={
        ...     "observation": {"width": 16, "height": 16}, "duration": 1.0})
        >>> rows[0].steps, rows[0].distance > 15, rows[0].crashed
        (10, True, False)
    """
    import gymnasium as gym

    from infogail_trl.envs.driving import GYM_IDS

    env = gym.make(GYM_IDS[scenario], config=dict(env_config or {})).unwrapped
    try:
        rows = []
        for s in env_seeds:
            # the expert of each episode is seeded from (seed, mode, s): episodes reproduce alone
            expert_seed = episode_seeds(seed, mode, int(s))[1]
            expert = make_driving_expert(scenario, mode=mode, seed=expert_seed, params=params)
            env.reset(seed=int(s))
            rows.append(replace(run_expert_episode(env, expert, seed=None), seed=int(s)))
        return rows
    finally:
        env.close()


def episode_seeds(seed: int, mode: int, attempt: int) -> tuple[int, int]:
    """``(env seed, expert seed)`` of one attempt: distinct per (seed, mode, attempt)."""
    state = np.random.SeedSequence([int(seed), int(mode), int(attempt)]).generate_state(2)
    return int(state[0] & 0x7FFFFFFF), int(state[1] & 0x7FFFFFFF)


def measure_expert_success(
    scenario: str,
    *,
    episodes_per_mode: int,
    seed: int = 0,
    out: str | os.PathLike[str] | None = None,
    env_config: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Success rate of each mode's expert over ``episodes_per_mode`` attempts.

    With ``out`` (a JSON-lines file) each episode's :class:`EpisodeResult` is appended as it
    ends and episodes already there are skipped, so an interrupted measurement resumes.

    Example:
        >>> r = measure_expert_success("turn", episodes_per_mode=1,
        ...                            env_config={"observation": {"width": 16, "height": 16}})
        >>> sorted(r["modes"]), r["modes"]["inner"]["episodes"]
        (['inner', 'outer'], 1)
    """
    import gymnasium as gym

    from infogail_trl.envs.driving import GYM_IDS

    env = gym.make(GYM_IDS[scenario], config=dict(env_config or {})).unwrapped
    done: dict[tuple[int, int], dict] = {}
    if out is not None and Path(out).exists():
        for line in Path(out).read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                done[(row["mode"], row["attempt"])] = row
    names = _EXPERTS[scenario].MODE_NAMES
    for mode in range(len(names)):
        for attempt in range(episodes_per_mode):
            if (mode, attempt) in done:
                continue
            env_seed, expert_seed = episode_seeds(seed, mode, attempt)
            expert = make_driving_expert(scenario, mode=mode, seed=expert_seed)
            row = {**asdict(run_expert_episode(env, expert, seed=env_seed)), "attempt": attempt}
            done[(mode, attempt)] = row
            if out is not None:
                with open(out, "a") as f:
                    f.write(json.dumps(row) + "\n")
    env.close()
    modes = {}
    for mode, name in enumerate(names):
        rows = [done[(mode, a)] for a in range(episodes_per_mode)]
        modes[name] = {
            "episodes": len(rows),
            "success": sum(r["success"] for r in rows),
            "success_rate": sum(r["success"] for r in rows) / len(rows),
            "crashed": sum(r["crashed"] for r in rows),
            "offroad": sum(r["offroad"] for r in rows),
            "wrong_mode": sum(
                not r["crashed"] and not r["offroad"] and r["mode_followed"] != mode for r in rows
            ),
        }
    return {"scenario": scenario, "seed": seed, "modes": modes}


if __name__ == "__main__":  # pragma: no cover - the measurement command of docs/driving.md
    import argparse

    parser = argparse.ArgumentParser(description="Measure the driving experts' success rates.")
    parser.add_argument("scenario", choices=sorted(_EXPERTS))
    parser.add_argument("--episodes-per-mode", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="JSON-lines file (resumable)")
    args = parser.parse_args()
    result = measure_expert_success(
        args.scenario, episodes_per_mode=args.episodes_per_mode, seed=args.seed, out=args.out
    )
    print(json.dumps(result, indent=1))

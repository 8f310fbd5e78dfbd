"""The driving tasks (paper, sections 4.2-4.5) on highway-env: pass, turn, traffic.

A task is this module plus ``configs/env/<scenario>.yaml`` (``task:
infogail_trl.tasks.driving:PassTask``, ``TurnTask``, ``TrafficTask``). Its env is
:func:`make_driving_env`: torchrl's ``GymEnv`` of the scenario's gymnasium id
(:mod:`infogail_trl.envs.driving`, whose frame ``pixels`` is ``uint8 [3, H, W]``) with
:func:`driving_transforms`: the critic/posterior's ``pixels_small`` (``uint8 [3, 50, 50]``) made
from the same frame by :class:`FrameResize` (torchrl's ``Resize``, in uint8). Keys: ``pixels``,
``pixels_small``, ``aux`` (speed, the two previous actions, crash flag), ``ego`` (evaluation
only), ``action`` ``[acc, steer]``.

Episodes end early on a crash or off the road (:attr:`DrivingTask.can_terminate`): train with
``trainer.termination=survival_offset`` and ``trainer.critic_reward_offset > 0``, so that every
step alive is paid and ending early never is.

The expert demonstrations are recorded through the registered ``infogail-record`` recorders
``pass``, ``turn`` and ``traffic`` (:func:`record_driving_demos`): failed demonstrations (crash,
off-road, wrong side or lane) are dropped and retried with the next seed.

Example:
    >>> from infogail_trl.tasks.driving import make_driving_env
    >>> env = make_driving_env("pass", config={"observation": {"width": 64, "height": 32}})
    >>> td = env.rollout(3)
    >>> td["pixels"].shape, td["pixels_small"].shape, td["aux"].shape
    (torch.Size([3, 3, 32, 64]), torch.Size([3, 3, 50, 50]), torch.Size([3, 6]))
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torchrl.envs import (
    Compose,
    EnvBase,
    Resize,
    Transform,
    TransformedEnv,
)
from torchrl.envs.libs.gym import GymEnv, GymWrapper
from torchvision.transforms.v2.functional import resize_image

from infogail_trl.data import DemoWriter, Recorder, RecorderOption, register_recorder
from infogail_trl.data.feature_cache import cached_features
from infogail_trl.envs.driving import AUX_DIM, EGO_FIELDS, GYM_IDS, register_driving_envs
from infogail_trl.evaluation.ablation import distance_metrics
from infogail_trl.evaluation.driving import (
    driving_compare_figure,
    driving_trajectory_figure,
    frame_strip_figure,
    scenario_road_lines,
    strip_frames,
)
from infogail_trl.evaluation.matching import code_mode_metrics
from infogail_trl.experts.driving import (
    episode_seeds,
    make_driving_expert,
    pass_side,
    turn_lane,
)
from infogail_trl.tasks.base import Task, TaskInputs
from infogail_trl.transforms.resnet_features import ResNetFeatures

__all__ = [
    "DrivingTask",
    "FrameResize",
    "PassTask",
    "TrafficTask",
    "TurnTask",
    "driving_transforms",
    "ensure_driving_demos",
    "make_driving_env",
    "record_driving_demos",
]

#: Steps per second of every scenario (policy and simulation frequency).
FREQUENCY = 10
_STORED_KEYS = ("pixels", "pixels_small", "aux", "ego", "action")
#: What a recorded ``action`` is (:func:`record_driving_demos`' ``labels``).
ACTION_LABELS = ("executed", "intended")
_FEATURE_OPTIONS = {"arch", "layer", "weights", "resize", "crop", "batch_size", "seed"}


class FrameResize(Resize):
    """torchrl's ``Resize`` (bilinear, antialiased) that keeps uint8 frames in uint8.

    torchrl's ``Resize`` calls torchvision's v1 ``resize``, which turns a uint8 frame into
    float32, resizes, rounds and casts back; torchvision's v2 ``resize_image`` runs torch's
    native uint8 antialiased kernel instead (a 110x200 frame to 50x50: about 2-3x faster here;
    values within 1 of the float path's). ``w`` is the width and ``h`` the height of the
    output. Float frames go through the same function (no cast).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = FrameResize(50, 50, in_keys=["pixels"], out_keys=["pixels_small"])
        >>> td = t(TensorDict(pixels=torch.zeros(3, 110, 200, dtype=torch.uint8)))
        >>> td["pixels_small"].shape, td["pixels_small"].dtype
        (torch.Size([3, 50, 50]), torch.uint8)
    """

    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        return resize_image(
            observation, [self.h, self.w], interpolation=self.interpolation, antialias=True
        )


def driving_transforms(*, small_size: int = 50) -> Compose:
    """``pixels_small`` ``uint8 [3, s, s]`` from the frame ``pixels`` ``uint8 [3, H, W]``.

    Example:
        >>> driving_transforms(small_size=50)[0].out_keys
        ['pixels_small']
    """
    return Compose(*_transform_list(small_size))


def _transform_list(small_size: int) -> list[Transform]:
    if int(small_size) < 1:
        raise ValueError(f"driving_transforms: small_size must be >= 1, got {small_size}")
    size = int(small_size)
    return [FrameResize(size, size, in_keys=["pixels"], out_keys=["pixels_small"])]


def _check_layout(gym_id: str, config: Mapping[str, Any]) -> None:
    layout = dict(config.get("observation") or {}).get("layout", "CHW")
    if layout != "CHW":
        raise ValueError(
            f"driving env {gym_id}: config['observation']['layout'] must be 'CHW' here (the "
            f"transforms, networks and demonstration files read [3, H, W] frames), got {layout!r}"
        )


def _gym_env(gym_id: str, config: Mapping[str, Any], device: Any = None) -> GymEnv:
    """One scenario as torchrl's ``GymEnv`` (module level: picklable for ``ParallelEnv``)."""
    _check_layout(gym_id, config)
    register_driving_envs()
    return GymEnv(gym_id, config=dict(config), device=device)


def _vector_env(
    gym_id: str, config: Mapping[str, Any], num_envs: int, device: Any = None
) -> GymWrapper:
    """``num_envs`` copies of one scenario stepped by gymnasium's ``SyncVectorEnv`` in this
    process, wrapped by torchrl's ``GymWrapper``: the batch is converted to a TensorDict once
    per step, where a ``SerialEnv`` converts each env's step (bench/driving.py measures both).
    ``AutoresetMode.DISABLED`` resets as torchrl does: only the envs that ``_reset`` names."""
    import gymnasium as gym

    if int(num_envs) < 1:
        raise ValueError(f"driving env {gym_id}: the env batch must be >= 1, got {num_envs}")
    _check_layout(gym_id, config)
    register_driving_envs()
    make = partial(gym.make, gym_id, config=dict(config))
    vector = gym.vector.SyncVectorEnv(
        [make] * int(num_envs), autoreset_mode=gym.vector.AutoresetMode.DISABLED
    )
    return GymWrapper(vector, device=device)


def make_driving_env(
    scenario: str,
    *,
    config: Mapping[str, Any] | None = None,
    seed: int | None = None,
    small_size: int = 50,
    batch_size: int | None = None,
    device: torch.device | str | None = None,
) -> TransformedEnv:
    """A driving scenario as a torchrl env: ``GymEnv`` (or a ``GymWrapper`` of a gymnasium
    vector env of ``batch_size``) + :func:`driving_transforms`.

    Args:
        scenario: ``"pass"``, ``"turn"`` or ``"traffic"``.
        config: the highway-env config overrides (``gym.make(id, config=...)``).
        seed: seeds the env (``set_seed``); ``None``: unseeded.
        small_size: side of ``pixels_small``.
        batch_size: ``None``: one unbatched ``GymEnv``; ``n``: ``n`` envs in gymnasium's
            ``SyncVectorEnv`` through torchrl's ``GymWrapper`` (batch ``[n]``).
        device: where the env's tensors are.

    Example:
        >>> env = make_driving_env("pass", config={"observation": {"width": 64, "height": 32},
        ...                                        "duration": 0.5}, seed=0, batch_size=2)
        >>> td = env.rollout(3)
        >>> td["pixels"].shape, td["pixels_small"].shape, td["aux"].shape
        (torch.Size([2, 3, 3, 32, 64]), torch.Size([2, 3, 3, 50, 50]), torch.Size([2, 3, 6]))
        >>> env.close()
    """
    if scenario not in GYM_IDS:
        raise ValueError(
            f"make_driving_env: unknown scenario {scenario!r}; known: {sorted(GYM_IDS)}"
        )
    if batch_size is None:
        base: EnvBase = _gym_env(GYM_IDS[scenario], dict(config or {}), device)
    else:
        base = _vector_env(GYM_IDS[scenario], dict(config or {}), int(batch_size), device)
    if seed is not None:
        base.set_seed(int(seed))
    return TransformedEnv(base, driving_transforms(small_size=small_size))


class DrivingTask(Task):
    """A highway-env driving scenario: pixels + aux observations, a scripted expert.

    Config (``configs/env/<scenario>.yaml``): ``n_envs``, ``horizon`` (steps at 10 Hz; sets the
    scenario's ``duration``), ``frame`` (``width``, ``height`` of ``pixels``), ``small_size``
    (side of ``pixels_small``, 50), ``scenario`` (highway-env config overrides), ``expert``
    (the expert's parameter ranges, ``{name: [low, high]}``), ``expert_noise`` (optional: the
    expert's OU noise when recording, ``{theta, sigma: [acc, steer]}``; default 0.3, [0.06, 0.08]),
    ``demos`` (``path``, ``episodes_per_mode``, ``seed``).
    """

    scenario: ClassVar[str] = ""
    mode_names: ClassVar[tuple[str, ...]] = ()
    can_terminate: ClassVar[bool] = True
    summary_metrics: ClassVar[tuple[str, ...]] = ("crash_rate", "mean_distance")

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """``(3, H, W)`` of ``pixels``."""
        frame = self.config.get("frame") or {}
        return (3, int(frame.get("height", 110)), int(frame.get("width", 200)))

    @property
    def small_size(self) -> int:
        return int(self.config.get("small_size", 50))

    def gym_config(self) -> dict[str, Any]:
        """The highway-env config of this task's env: ``scenario`` + frame size + duration."""
        config = dict(self.config.get("scenario") or {})
        _, height, width = self.frame_shape
        config["observation"] = {
            **dict(config.get("observation") or {}),
            "width": width,
            "height": height,
        }
        config["duration"] = self.horizon / FREQUENCY
        return config

    # ------------------------------------------------------------------ features
    def features_transform(self) -> ResNetFeatures | None:
        """The frozen trunk of ``features`` (``pixels`` -> ``features``); ``None`` without one.

        Config ``features``: ``arch``, ``layer``, ``weights`` (``imagenet``, a state-dict path or
        ``null``: random init with ``seed``), ``resize`` ``[H, W]``, ``crop``, ``batch_size``;
        ``null``: the policy reads ``pixels`` itself.
        """
        spec = self._features_spec()
        if spec is None:
            return None
        return ResNetFeatures(in_keys=["pixels"], out_keys=["features"], **spec)

    def _features_spec(self) -> dict[str, Any] | None:
        """The checked ``features`` options (``resize`` and ``crop`` as tuples), or ``None``."""
        spec = self.config.get("features")
        if not spec:
            return None
        spec = dict(spec)
        unknown = set(spec) - _FEATURE_OPTIONS
        if unknown:
            raise ValueError(
                f"{type(self).__name__}: unknown env.features options {sorted(unknown)}; "
                f"known: {sorted(_FEATURE_OPTIONS)}"
            )
        for key in ("resize", "crop"):
            if spec.get(key) is not None:
                spec[key] = tuple(int(v) for v in spec[key])
        return spec

    @property
    def feature_shape(self) -> tuple[int, ...] | None:
        """Shape of ``features`` per step (``None`` without a trunk), computed once.

        From shapes alone: the same trunk built on the ``meta`` device without its weights (the
        shape does not depend on them), so no weights are loaded or drawn and torch's global
        RNG is left as it was.
        """
        if not self.config.get("features"):
            return None
        if getattr(self, "_feature_shape", None) is None:
            spec = {**self._features_spec(), "weights": None, "seed": 0}
            with torch.device("meta"):
                transform = ResNetFeatures(in_keys=["pixels"], out_keys=["features"], **spec)
            self._feature_shape = tuple(transform.feature_shape(self.frame_shape))
        return self._feature_shape

    @property
    def inputs(self) -> TaskInputs:
        features = self.feature_shape
        return TaskInputs(
            action_dim=2,
            observation_shape=features if features is not None else self.frame_shape,
            observation_key="features" if features is not None else "pixels",
            aux_dim=AUX_DIM,
            aux_key="aux",
            critic_observation_key="pixels_small",
            critic_observation_shape=(3, self.small_size, self.small_size),
        )

    def make_base_env(
        self, *, batch_size: int, seed: int, device: torch.device | str | None = None
    ) -> EnvBase:
        """``batch_size`` envs of the scenario (``[3, H, W]`` frames) in one gymnasium
        ``SyncVectorEnv`` wrapped by torchrl's ``GymWrapper``, seeded."""
        env = _vector_env(GYM_IDS[self.scenario], self.gym_config(), int(batch_size), device)
        env.set_seed(int(seed))
        return env

    def transforms(self) -> list[Transform]:
        """The task's own transforms (before the latent code): :func:`driving_transforms`, then
        the frozen trunk of :meth:`features_transform` (frames of all envs in one batch)."""
        features = self.features_transform()
        return [*_transform_list(self.small_size), *([features] if features is not None else [])]

    # ------------------------------------------------------------------ demonstrations
    def recorder_config(self) -> dict[str, Any]:
        """The ``infogail-record`` options that record this task's demonstrations."""
        demos = self.config.get("demos") or {}
        _, height, width = self.frame_shape
        return {
            "episodes_per_mode": int(demos.get("episodes_per_mode", 1)),
            "horizon": self.horizon,
            "seed": int(demos.get("seed", 0)),
            "width": width,
            "height": height,
            "small_size": self.small_size,
            "config": json.dumps(
                {
                    "scenario": dict(self.config.get("scenario") or {}),
                    "expert": dict(self.config.get("expert") or {}),
                    # only when set, so files recorded before the key existed still match
                    **({"noise": noise} if (noise := self._expert_noise()) else {}),
                },
                sort_keys=True,
            ),
            "labels": str(demos.get("labels", "executed")),
        }

    def _expert_noise(self) -> dict[str, Any]:
        noise = self.config.get("expert_noise") or {}
        return {k: (list(v) if k == "sigma" else v) for k, v in dict(noise).items()}

    def ensure_demos(self, path: Path) -> Path:
        return ensure_driving_demos(path, env=self.scenario, **self.recorder_config())

    def demo_keys(self) -> list:
        """The keys read from the file: the networks' inputs (``pixels`` for ``features``),
        ``ego`` and ``mode``."""
        keys = [k for k in self.inputs.keys() if k != "features"]
        if self.config.get("features"):
            keys.insert(0, "pixels")
        return [*keys, "ego", "mode"]

    def load_demos(self, *, data_root: str | os.PathLike[str] | None = None) -> TensorDictBase:
        """The expert's steps; with a trunk, ``features`` replace ``pixels`` (computed once per
        file and trunk, then read from the cache next to the file: :func:`cached_features`)."""
        from infogail_trl.data import load_demos

        path = self.ensure_demos(self.demo_path(data_root=data_root))
        demos = load_demos(path, keys=self.demo_keys())
        features = self.features_transform()
        if features is None:
            return demos
        cached = cached_features(demos, features, demo_path=path)
        return demos.exclude("pixels").update(cached)

    # ------------------------------------------------------------------ evaluation
    def trajectory_mode(self, ego: torch.Tensor) -> int:
        """The mode one episode's ``ego`` ``[T, 8]`` followed (-1: none)."""
        raise NotImplementedError

    def mode_metrics(
        self, rollout: TensorDictBase, code_index: torch.Tensor, num_codes: int
    ) -> dict[str, Any]:
        """Modes per code (:func:`code_mode_metrics`), ``crash_rate``, and the distance [m]
        driven in each trajectory's first episode (x travelled until its crash or the horizon:
        the paper's "average distance"): ``distances``, their ``mean_distance``,
        ``median_distance`` and ``std_distance``."""
        ego, alive = _episode_egos(rollout)
        modes = [self.trajectory_mode(e) if ok else -1 for e, ok in zip(ego, alive, strict=True)]
        metrics = code_mode_metrics(
            torch.tensor(modes),
            code_index,
            num_codes=num_codes,
            num_modes=len(self.mode_names),
        )
        distances = _distances(ego)
        metrics.update(distance_metrics(distances, [not ok for ok in alive]))
        metrics["distances"] = [round(d, 2) for d in distances]
        metrics["mode_names"] = list(self.mode_names)
        return metrics

    def rollout_metrics(self, batch: TensorDictBase) -> dict[str, float]:
        """``mean_distance`` and ``crash_rate`` of the first episode of each env of a training
        batch (the collector resets the envs at each batch): the learning curve of Table 2."""
        ego, alive = _episode_egos(batch)
        return distance_metrics(_distances(ego), [not ok for ok in alive])

    def trajectories(self, rollout: TensorDictBase) -> dict[str, torch.Tensor]:
        """Per rollout: ``ego`` ``[n, T + 1, 8]``, ``code_index``, ``length`` (rows of its first
        episode), ``crashed``, and ``frames`` (a strip of 6 frames per code) when ``pixels``
        are in the rollout."""
        ego = _ego_sequence(rollout)
        length, crashed = _episode_ends(rollout, ego.shape[1])
        code_index = rollout.get("code_index")[:, 0].cpu()
        kept = {"ego": ego.cpu(), "code_index": code_index, "length": length, "crashed": crashed}
        # a strip of frames per code, when every code up to the largest was rolled out
        if "pixels" in rollout.keys() and code_index.unique().numel() == code_index.max() + 1:
            kept["frames"] = strip_frames(
                rollout.get("pixels").cpu(), code_index, k=6, length=(length - 1).clamp(min=1)
            )
        return kept

    def figure_options(self) -> dict[str, Any]:
        """The road and panel layout of this scenario's trajectory figures."""
        turn = self.scenario == "turn"
        return {
            "road": scenario_road_lines(self.scenario, config=self.gym_config()),
            "equal_aspect": turn,
            "panel_size": (5.0, 4.0) if turn else (7.0, 3.0),
        }

    def figures(
        self, trajectories: Mapping[str, torch.Tensor], *, out_dir: Path, label: str
    ) -> list[Path]:
        out_dir = Path(out_dir)
        paths = [
            driving_trajectory_figure(
                trajectories,
                out=out_dir / "trajectories.png",
                title=f"{label}: trajectories by code",
                **self.figure_options(),
            )
        ]
        if "frames" in trajectories:
            paths.append(frame_strip_figure(trajectories["frames"], out=out_dir / "frames.png"))
        return paths

    def compare_figure(
        self,
        *,
        expert: TensorDictBase,
        runs: Sequence[tuple[str, Mapping[str, torch.Tensor]]],
        out: Path,
        expert_per_mode: int = 10,
    ) -> Path:
        return driving_compare_figure(
            expert,
            runs,
            out=Path(out),
            expert_per_mode=expert_per_mode,
            **self.figure_options(),
        )


def _ego_sequence(rollout: TensorDictBase) -> torch.Tensor:
    """``[n, T + 1, 8]``: the ego at the first step and after each step (``[n, T, 8]`` for
    demos, which store no ``("next", "ego")``). After an episode ends, ``("next", "ego")`` is
    where it ended (the next row of ``ego`` is already the reset state)."""
    ego = rollout.get("ego", None)
    if ego is None:
        raise KeyError(
            "mode_metrics: the rollout lacks 'ego' (the driving env's evaluation-only vector)"
        )
    after = rollout.get(("next", "ego"), None)
    return ego if after is None else torch.cat([ego[:, :1], after], dim=1)


def _episode_ends(rollout: TensorDictBase, rows: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per trajectory: the rows of :func:`_ego_sequence` up to its first episode's end, and
    whether that episode terminated (crash, off-road)."""
    if rollout.batch_dims != 2:
        raise ValueError(
            f"mode_metrics: the rollout must be [n_traj, T], got batch {tuple(rollout.shape)}"
        )
    never = torch.zeros(rollout.shape, dtype=torch.bool, device=rollout.device)
    # demonstrations loaded without their done flags hold whole successful episodes
    terminated = rollout.get(("next", "terminated"), never).reshape(rollout.shape)
    done = rollout.get(("next", "done"), never).reshape(rollout.shape)
    steps = rollout.shape[1]
    first = torch.where(done.any(1), done.long().argmax(1), steps - 1)
    crashed = (terminated & (torch.arange(steps, device=done.device) <= first[:, None])).any(1)
    return (first + 2).clamp(max=rows).cpu(), crashed.cpu()


def _distances(ego: Sequence[torch.Tensor]) -> list[float]:
    x = EGO_FIELDS.index("x")
    return [float(e[-1, x] - e[0, x]) for e in ego]


def _episode_egos(rollout: TensorDictBase) -> tuple[list[torch.Tensor], list[bool]]:
    """Per trajectory: the ego vectors up to its first end, and whether it ended alive."""
    ego = _ego_sequence(rollout)
    length, crashed = _episode_ends(rollout, ego.shape[1])
    return [ego[i, :n].cpu() for i, n in enumerate(length.tolist())], (~crashed).tolist()


class PassTask(DrivingTask):
    """Pass a slower car on the left (mode 0) or the right (mode 1); config ``env=pass``.

    Example:
        >>> from infogail_trl.tasks import load_task
        >>> task = load_task({"task": "infogail_trl.tasks.driving:PassTask", "n_envs": 1,
        ...                   "horizon": 5, "frame": {"width": 64, "height": 32}})
        >>> task.inputs.observation_shape, task.inputs.critic_observation_shape
        ((3, 32, 64), (3, 50, 50))
    """

    scenario = "pass"
    mode_names = ("left", "right")

    def trajectory_mode(self, ego: torch.Tensor) -> int:
        return pass_side(ego.numpy())


class TurnTask(DrivingTask):
    """Take the curve in the inner (mode 0) or outer (mode 1) lane; config ``env=turn``.

    Example:
        >>> from infogail_trl.tasks import load_task
        >>> task = load_task({"task": "infogail_trl.tasks.driving:TurnTask", "n_envs": 1,
        ...                   "horizon": 5, "frame": {"width": 64, "height": 32}})
        >>> task.mode_names, task.horizon
        (('inner', 'outer'), 5)
    """

    scenario = "turn"
    mode_names = ("inner", "outer")

    def trajectory_mode(self, ego: torch.Tensor) -> int:
        straight = float((self.config.get("scenario") or {}).get("straight", 60.0))
        return turn_lane(ego.numpy(), curve_x=straight)


class TrafficTask(DrivingTask):
    """Long-horizon driving among IDM/MOBIL cars (Table 2: distance); config ``env=traffic``.

    One expert mode (``"drive"``); ``mean_distance`` (x travelled) and ``crash_rate`` are its
    metrics.

    Example:
        >>> from infogail_trl.tasks import load_task
        >>> task = load_task({"task": "infogail_trl.tasks.driving:TrafficTask", "n_envs": 1,
        ...                   "horizon": 5, "frame": {"width": 64, "height": 32}})
        >>> task.mode_names, task.can_terminate, task.summary_metrics
        (('drive',), True, ('crash_rate', 'mean_distance'))
    """

    scenario = "traffic"
    mode_names = ("drive",)

    def trajectory_mode(self, ego: torch.Tensor) -> int:
        return 0


# ---------------------------------------------------------------------- recording
def _parse_overrides(config: str) -> dict[str, Any]:
    try:
        parsed = json.loads(config) if config else {}
    except json.JSONDecodeError as err:
        raise ValueError(f"driving recorder: --config must be a JSON object: {err}") from None
    if not isinstance(parsed, dict) or set(parsed) - {"scenario", "expert", "noise"}:
        raise ValueError(
            "driving recorder: --config must be a JSON object with keys 'scenario' (highway-env "
            "config), 'expert' (parameter ranges) and/or 'noise' (the expert's OU noise: "
            f"'theta', 'sigma' [acc, steer]), got {config!r}"
        )
    noise = parsed.get("noise") or {}
    if not isinstance(noise, dict) or set(noise) - {"theta", "sigma"}:
        raise ValueError(
            "driving recorder: --config 'noise' must be an object with keys 'theta' and/or "
            f"'sigma' ([acc, steer]), got {noise!r}"
        )
    if "sigma" in noise and (not isinstance(noise["sigma"], list) or len(noise["sigma"]) != 2):
        raise ValueError(
            "driving recorder: --config noise.sigma must be [acc, steer] (2 numbers), got "
            f"{noise['sigma']!r}"
        )
    return parsed


def _expert_options(config: str) -> dict[str, Any]:
    """The expert's keyword arguments from the recorder's ``config`` JSON: its parameter
    ranges (``"expert"``) and its OU noise (``"noise"``: ``theta``, ``sigma`` [acc, steer])."""
    parsed = _parse_overrides(config)
    noise = parsed.get("noise") or {}
    return {
        "params": dict(parsed.get("expert") or {}),
        **({"noise_theta": float(noise["theta"])} if "theta" in noise else {}),
        **({"noise_sigma": tuple(float(v) for v in noise["sigma"])} if "sigma" in noise else {}),
    }


def _recording_gym_config(*, horizon: int, width: int, height: int, config: str) -> dict[str, Any]:
    scenario = dict(_parse_overrides(config).get("scenario") or {})
    scenario["observation"] = {
        **dict(scenario.get("observation") or {}),
        "width": width,
        "height": height,
    }
    scenario["duration"] = horizon / FREQUENCY
    return scenario


def record_driving_demos(
    writer: DemoWriter,
    *,
    env: str,
    episodes_per_mode: int,
    horizon: int,
    seed: int,
    width: int = 200,
    height: int = 110,
    small_size: int = 50,
    config: str = "{}",
    labels: str = "executed",
    max_failures: int | None = None,
) -> dict[str, int]:
    """Record ``episodes_per_mode`` successful expert demonstrations of each mode of ``env``.

    ``labels``: the recorded ``action`` is the one the car executed (``"executed"``: the
    controller's command plus the expert's OU noise, as a person's recording holds), or the
    command alone (``"intended"``: DART-style labels, Laskey et al. 2017: the noise still moves
    the car, so the demonstrations show the corrections from where it put it).

    Modes alternate (0, 1, 0, 1, ...); a failed attempt (crash, off-road, wrong side or lane,
    shorter than ``horizon``) is not written and the mode is retried with its next attempt's
    seeds (:func:`~infogail_trl.experts.driving.episode_seeds`). Each written episode holds
    ``pixels``, ``pixels_small``, ``aux``, ``ego``, ``action``, ``mode``, ``episode_seed`` and
    ``("next", reward/done/terminated/truncated)``; the writer commits it at once, so an
    interrupted recording keeps its complete demonstrations. Returns the failures per mode.
    """
    if episodes_per_mode < 1 or horizon < 2:
        raise ValueError(
            f"{env} recorder: episodes_per_mode >= 1 and horizon >= 2 are required, got "
            f"{episodes_per_mode}, {horizon}"
        )
    if labels not in ACTION_LABELS:
        raise ValueError(f"{env} recorder: labels must be one of {ACTION_LABELS}, got {labels!r}")
    expert_options = _expert_options(config)
    gym_config = _recording_gym_config(horizon=horizon, width=width, height=height, config=config)
    torch_env = make_driving_env(env, config=gym_config, small_size=small_size)
    gym_env = torch_env.base_env._env
    limit = max_failures if max_failures is not None else 2 * episodes_per_mode + 10
    names = make_driving_expert(env, mode=0).MODE_NAMES
    attempts, failures = [0] * len(names), [0] * len(names)
    try:
        for _ in range(episodes_per_mode):
            for mode in range(len(names)):
                while True:
                    env_seed, expert_seed = episode_seeds(seed, mode, attempts[mode])
                    attempts[mode] += 1
                    expert = make_driving_expert(env, mode=mode, seed=expert_seed, **expert_options)
                    episode = _expert_episode(
                        torch_env, gym_env, expert, env_seed, horizon, labels=labels
                    )
                    if episode is not None:
                        writer.write_episode(episode)
                        break
                    failures[mode] += 1
                    if failures[mode] > limit:
                        raise RuntimeError(
                            f"{env} recorder: the {names[mode]} expert failed {failures[mode]} "
                            f"times (limit {limit}); its parameters or the scenario are off"
                        )
    finally:
        torch_env.close()
    return dict(zip(names, failures, strict=True))


def _expert_episode(
    torch_env: TransformedEnv,
    gym_env: Any,
    expert: Any,
    env_seed: int,
    horizon: int,
    *,
    labels: str = "executed",
) -> TensorDictBase | None:
    """One expert episode through the torchrl env, or ``None`` when it failed; its ``action``
    is the executed one or the expert's :attr:`~DrivingExpert.intended` one (``labels``)."""
    torch_env.set_seed(env_seed)
    td = torch_env.reset()
    expert.reset(gym_env)
    intended = []

    def policy(tensordict: TensorDictBase) -> TensorDictBase:
        action = torch.as_tensor(expert(gym_env))
        intended.append(torch.as_tensor(expert.intended))
        return tensordict.set("action", action)

    with torch.no_grad():
        traj = torch_env.rollout(horizon, policy, auto_reset=False, tensordict=td)
    if traj.shape[0] != horizon or bool(traj.get(("next", "terminated")).any()):
        return None
    ego = torch.cat([traj.get("ego"), traj.get(("next", "ego"))[-1:]]).numpy()
    if expert.mode_followed(ego, gym_env) != expert.mode:
        return None
    keep = traj.select(*_STORED_KEYS)
    if labels == "intended":
        keep.set("action", torch.stack(intended).to(keep.get("action").dtype))
    for key in ("reward", "done", "terminated", "truncated"):
        keep.set(("next", key), traj.get(("next", key)))
    keep.set("mode", torch.full((horizon,), expert.mode, dtype=torch.long))
    keep.set("episode_seed", torch.full((horizon,), env_seed, dtype=torch.long))
    return keep


def _recorder_metadata(
    env: str,
    *,
    episodes_per_mode: int,
    horizon: int,
    seed: int,
    width: int,
    height: int,
    small_size: int,
    config: str,
    labels: str,
) -> dict[str, Any]:
    expert = make_driving_expert(env, mode=0, **_expert_options(config))
    return {
        "env_config": {
            "gym_id": GYM_IDS[env],
            "config": _recording_gym_config(
                horizon=horizon, width=width, height=height, config=config
            ),
            "small_size": small_size,
        },
        "seed": seed,
        "expert": {
            "name": type(expert).__name__,
            "ranges": {k: list(v) for k, v in expert.ranges.items()},
            "noise": {"theta": expert.noise.theta, "sigma": expert.noise.sigma.tolist()},
            "labels": labels,
            "episodes_per_mode": episodes_per_mode,
        },
        "mode_names": list(expert.MODE_NAMES),
    }


def _recorder(env: str, description: str, *, episodes: int, horizon: int) -> Recorder:
    def record(writer: DemoWriter, **options: Any) -> None:
        record_driving_demos(writer, env=env, **options)

    return Recorder(
        env_id=env,
        description=description,
        options=(
            RecorderOption(
                "episodes_per_mode", int, episodes, "successful demonstrations per mode"
            ),
            RecorderOption("horizon", int, horizon, "steps per demonstration (10 Hz)"),
            RecorderOption("seed", int, 0, "seed of the episodes and the expert"),
            RecorderOption("width", int, 200, "frame width [px]"),
            RecorderOption("height", int, 110, "frame height [px]"),
            RecorderOption("small_size", int, 50, "side of pixels_small [px]"),
            RecorderOption(
                "config",
                str,
                "{}",
                'JSON overrides: {"scenario": {highway-env config}, "expert": {ranges}, '
                '"noise": {"theta": 0.3, "sigma": [acc, steer]}}',
            ),
            RecorderOption(
                "labels",
                str,
                "executed",
                "recorded action: executed (command + noise) or intended (the command)",
            ),
        ),
        metadata=partial(_recorder_metadata, env),
        record=record,
    )


def register_driving_recorders() -> None:
    """Register the ``pass``, ``turn`` and ``traffic`` recorders of ``infogail-record``.

    Defaults are the paper's sizes: pass and turn 2 x 40 demonstrations of 100 steps, traffic
    20 of 500 (idempotent).
    """
    from infogail_trl.data import available_recorders

    for env, description, episodes, horizon in (
        ("pass", "pass a slower car on the left or the right (highway-env)", 40, 100),
        ("turn", "take a curve in the inner or the outer lane (highway-env)", 40, 100),
        ("traffic", "drive 500 steps among IDM/MOBIL cars (highway-env, one mode)", 20, 500),
    ):
        if env not in available_recorders():
            register_recorder(_recorder(env, description, episodes=episodes, horizon=horizon))


register_driving_recorders()


def ensure_driving_demos(path: str | os.PathLike[str], *, env: str, **options: Any) -> Path:
    """The demonstration file of recorder ``env`` with ``options``, recorded if absent.

    An existing file is reused when its metadata records the same recorder and options;
    otherwise a ``ValueError`` names the differing options. A person's recording
    (``infogail-record --human``, recorder kind ``"human"``) is reused when it is of the same
    scenario with the same frame sizes (``width``, ``height``, ``small_size``): the networks only
    need the frames to fit.
    """
    from infogail_trl.data import get_recorder, read_demo_metadata, record_demos

    wanted = get_recorder(env).resolve(options)
    path = Path(path)
    if not path.exists():
        return record_demos(path, env=env, atomic=True, **wanted)
    stored = read_demo_metadata(path).get("recorder") or {}
    if stored.get("kind") == "human":
        have = stored.get("config") or {}
        diff = [f"env: file has {stored.get('env')!r}, requested {env!r}"] * (
            stored.get("env") != env
        ) + [
            f"{k}: file has {have.get(k)!r}, requested {wanted.get(k)!r}"
            for k in ("width", "height", "small_size")
            if have.get(k) != wanted.get(k)
        ]
        if diff:
            raise ValueError(
                f"{path}: a human recording that does not fit this task ({'; '.join(diff)}); "
                "record it with the task's frame sizes"
            )
        return path
    # a file recorded before an option existed was recorded with that option's default
    have = {**get_recorder(env).resolve({}), **(stored.get("config") or {})}
    if stored.get("env") != env or have != wanted:
        diff = [f"env: file has {stored.get('env')!r}, requested {env!r}"] * (
            stored.get("env") != env
        ) + [
            f"{k}: file has {have.get(k)!r}, requested {v!r}"
            for k, v in wanted.items()
            if have.get(k) != v
        ]
        raise ValueError(
            f"{path} was recorded with another config ({'; '.join(diff)}); delete it or use "
            "another path"
        )
    return path

"""Human demonstrations: drive a continuous-action highway-env task by keyboard or gamepad.

:class:`HumanRecorder` opens a pygame window and runs the env in real time (its policy
frequency, 10 Hz for the driving tasks). Before each demonstration the person picks the mode
they mean to drive (a digit key), then drives with the arrow keys (or WASD, or a gamepad's left
stick): the applied steering and acceleration follow the keys' targets at a bounded rate and
return to zero on release (:class:`Ramp`, :class:`DriverInput`), rather than highway-env's
bang-bang manual control. Speed, mode and step are shown on screen. At the end of each
demonstration the person keeps it (Enter / K) or discards it (Backspace / D); kept ones are
written through :class:`~infogail_trl.data.DemoWriter` with the actions actually applied (after
ramps and clipping), the mode label under ``mode`` and the episode's reset seed under
``episode_seed``. A demonstration that ended in a crash or off the road is not kept (unless
``allow_failed``). :func:`record_human` is the ``infogail-record --env pass --human`` entry.

Keys: mode prompt: ``1`` ... ``9`` pick the mode, Esc / Q quit. Driving: arrows or WASD, Esc
abandons the demonstration. Review: Enter / K / Space keep, Backspace / D / Delete discard.
Gamepad: left stick (axis 0 steering, axis 1 acceleration, up = faster); in the prompts button
``i`` picks mode ``i``, button 0 keeps and button 1 discards. Closing the window or Ctrl-C
ends the session; the demonstrations kept so far stay in the file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import step_mdp

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # no banner on stdout
import pygame  # noqa: E402

from infogail_trl.data.writer import Compression, DemoWriter  # noqa: E402

__all__ = [
    "ACCEL_RAMP",
    "DRIVING_KEYS",
    "STEER_RAMP",
    "DriverInput",
    "HumanRecorder",
    "HumanSession",
    "Ramp",
    "record_human",
    "record_human_with_options",
]

EventSource = Callable[[], Iterable["pygame.event.Event"]]

#: What a driving demonstration stores, as the scripted experts' files do
#: (``infogail_trl.tasks.driving.record_driving_demos``), plus ``mode`` and ``episode_seed``.
DRIVING_KEYS: tuple[NestedKey, ...] = (
    "pixels",
    "pixels_small",
    "aux",
    "ego",
    "action",
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)


@dataclass(frozen=True)
class Ramp:
    """How one control (steering or acceleration) follows its input, per env step.

    A held key asks for ``target`` (normalised units, the env's action range is [-1, 1]); a
    gamepad axis asks for its position times ``target``. The applied value moves towards that
    target by at most ``rise`` per step while it grows in magnitude and by at most ``fall`` per
    step while it shrinks (release, or a reversal), so nothing jumps.

    Example:
        >>> from infogail_trl.recording import Ramp
        >>> ramp = Ramp(rise=0.25, fall=0.5)
        >>> values, v = [], 0.0
        >>> for target in [1, 1, 1, 1, 1, 0, 0, 0]:
        ...     v = ramp.follow(v, target * ramp.target)
        ...     values.append(v)
        >>> values
        [0.25, 0.5, 0.75, 1.0, 1.0, 0.5, 0.0, 0.0]
    """

    rise: float
    fall: float
    target: float = 1.0

    def __post_init__(self) -> None:
        for name in ("rise", "fall", "target"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 < value <= 2):
                raise ValueError(f"Ramp: {name} must be a number in (0, 2], got {value!r}")

    def follow(self, value: float, target: float) -> float:
        """The next value: ``value`` moved towards ``target`` at the bounded rate, in [-1, 1]."""
        growing = abs(target) > abs(value) and target * value >= 0
        rate = self.rise if growing else self.fall
        value = value + min(max(target - value, -rate), rate)
        return min(max(value, -1.0), 1.0)


# At 10 Hz: full keyboard steering (half the range: pi/16 rad in the driving tasks, above the
# ~0.42 a 30 m curve needs at 12 m/s) after 1 s, back to zero in 0.33 s; keyboard acceleration
# 0.6 of the range (3 m/s^2 at +-5) after 0.6 s, released in 0.3 s.
STEER_RAMP = Ramp(rise=0.05, fall=0.15, target=0.5)
ACCEL_RAMP = Ramp(rise=0.1, fall=0.2, target=0.6)

_STEER_LEFT = (pygame.K_LEFT, pygame.K_a)
_STEER_RIGHT = (pygame.K_RIGHT, pygame.K_d)
_ACCEL = (pygame.K_UP, pygame.K_w)
_BRAKE = (pygame.K_DOWN, pygame.K_s)
_DRIVING_KEYS = frozenset(_STEER_LEFT + _STEER_RIGHT + _ACCEL + _BRAKE)


class DriverInput:
    """Keyboard (and gamepad) state -> the applied (acceleration, steering), ramped.

    Feed every pygame event to :meth:`handle_event`; call :meth:`step` once per env step.
    Keyboard: Left/Right (A/D) steer (right is positive, as in highway-env), Up/Down (W/S)
    accelerate and brake; opposite keys held together cancel. While no driving key is held, a
    gamepad's axes (``steer_axis``, ``accel_axis``; pushed up is faster) give the targets,
    outside a ``deadzone``.

    Example:
        >>> import pygame
        >>> from infogail_trl.recording import DriverInput, Ramp
        >>> driver = DriverInput(steer=Ramp(rise=0.1, fall=0.2, target=0.3))
        >>> driver.handle_event(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_RIGHT))
        >>> [driver.step()[1] for _ in range(4)]
        [0.1, 0.2, 0.3, 0.3]
        >>> driver.handle_event(pygame.event.Event(pygame.KEYUP, key=pygame.K_RIGHT))
        >>> [round(driver.step()[1], 6) for _ in range(3)]
        [0.1, 0.0, 0.0]
    """

    def __init__(
        self,
        *,
        steer: Ramp = STEER_RAMP,
        accel: Ramp = ACCEL_RAMP,
        joystick: Any | None = None,
        steer_axis: int = 0,
        accel_axis: int = 1,
        deadzone: float = 0.1,
    ) -> None:
        if not isinstance(steer, Ramp) or not isinstance(accel, Ramp):
            raise TypeError(f"DriverInput: steer and accel must be Ramp, got {steer!r}, {accel!r}")
        if not 0 <= deadzone < 1:
            raise ValueError(f"DriverInput: deadzone must be in [0, 1), got {deadzone!r}")
        self.steer_ramp = steer
        self.accel_ramp = accel
        self.joystick = joystick
        self.steer_axis = int(steer_axis)
        self.accel_axis = int(accel_axis)
        self.deadzone = float(deadzone)
        self.held: set[int] = set()
        self.acceleration = 0.0
        self.steering = 0.0

    def handle_event(self, event: pygame.event.Event) -> None:
        """Track held driving keys and gamepads plugged in or out."""
        if event.type == pygame.KEYDOWN and event.key in _DRIVING_KEYS:
            self.held.add(event.key)
        elif event.type == pygame.KEYUP:
            self.held.discard(event.key)
        elif event.type == pygame.JOYDEVICEADDED and self.joystick is None:
            self.joystick = pygame.joystick.Joystick(event.device_index)
        elif event.type == pygame.JOYDEVICEREMOVED and self.joystick is not None:
            if getattr(self.joystick, "get_instance_id", lambda: None)() == event.instance_id:
                self.joystick = None

    def _axis(self, index: int) -> float:
        try:
            value = float(self.joystick.get_axis(index))
        except (pygame.error, AttributeError, IndexError):
            return 0.0
        if abs(value) < self.deadzone:
            return 0.0
        return max(-1.0, min(1.0, value))

    def targets(self) -> tuple[float, float]:
        """(acceleration, steering) asked for by the input now, before ramping."""
        held = self.held
        steer = (any(k in held for k in _STEER_RIGHT)) - (any(k in held for k in _STEER_LEFT))
        accel = (any(k in held for k in _ACCEL)) - (any(k in held for k in _BRAKE))
        steer_target = steer * self.steer_ramp.target
        accel_target = accel * self.accel_ramp.target
        if self.joystick is not None and not (held & _DRIVING_KEYS):
            steer_target = self._axis(self.steer_axis) * self.steer_ramp.target
            accel_target = -self._axis(self.accel_axis) * self.accel_ramp.target
        return accel_target, steer_target

    def step(self) -> tuple[float, float]:
        """Advance the ramps one env step; returns the (acceleration, steering) to apply."""
        accel_target, steer_target = self.targets()
        self.acceleration = self.accel_ramp.follow(self.acceleration, accel_target)
        self.steering = self.steer_ramp.follow(self.steering, steer_target)
        return self.acceleration, self.steering

    def reset(self) -> None:
        """Zero the applied controls (the keys held stay held)."""
        self.acceleration = 0.0
        self.steering = 0.0


@dataclass
class HumanSession:
    """What a recording session did: demonstrations kept per mode, discarded, and why it ended."""

    kept: dict[int, int]
    discarded: int = 0
    quit: bool = False  # True: the person closed the window or pressed Esc / Ctrl-C

    @property
    def total_kept(self) -> int:
        return sum(self.kept.values())


class _Quit(Exception):
    """The person closed the window (or pressed Esc at the mode prompt)."""


def _gym_unwrapped(env: EnvBase) -> Any:
    """The highway-env env inside a torchrl ``GymEnv``/``GymWrapper`` (through transforms)."""
    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    gym_env = getattr(base, "_env", None)
    if gym_env is None or not hasattr(gym_env, "unwrapped"):
        raise TypeError(
            "HumanRecorder: expected a torchrl GymEnv/GymWrapper of a highway-env env running "
            f"in this process (optionally in a TransformedEnv), got {type(base).__name__}"
        )
    return gym_env.unwrapped


def _action_layout(unwrapped: Any, action_shape: torch.Size) -> tuple[str, ...]:
    """Names of the action's entries: ('acceleration', 'steering'), or one of them."""
    action_type = getattr(unwrapped, "action_type", None)
    if action_type is None:
        raise TypeError(
            f"HumanRecorder: expected a highway-env env (with an action_type), got "
            f"{type(unwrapped).__name__}"
        )
    from highway_env.envs.common.action import ContinuousAction, DiscreteAction

    if not isinstance(action_type, ContinuousAction) or isinstance(action_type, DiscreteAction):
        raise TypeError(
            "HumanRecorder: expected a highway-env ContinuousAction action type, got "
            f"{type(action_type).__name__} (configure action type 'ContinuousAction')"
        )
    names = ("acceleration",) * bool(action_type.longitudinal) + ("steering",) * bool(
        action_type.lateral
    )
    if action_shape[-1:] != torch.Size([len(names)]):
        raise ValueError(
            f"HumanRecorder: the env's action has shape {list(action_shape)}, expected "
            f"[..., {len(names)}] for {names}"
        )
    return names


def _json_safe(value: Any) -> Any:
    """``value`` as JSON data (numpy numbers and arrays to lists, anything else to str)."""
    return json.loads(json.dumps(value, default=_json_default))


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _hwc_frame(frame: Any) -> np.ndarray | None:
    """A uint8 ``[H, W, 3]`` image from a frame tensor/array (``[3, H, W]``, ``[1, ...]``)."""
    if frame is None:
        return None
    array = frame.detach().cpu().numpy() if isinstance(frame, torch.Tensor) else np.asarray(frame)
    while array.ndim > 3 and array.shape[0] == 1:
        array = array[0]
    if array.ndim == 3 and array.shape[0] in (1, 3) and array.shape[-1] not in (1, 3):
        array = array.transpose(1, 2, 0)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[-1] not in (1, 3):
        return None
    if array.shape[-1] == 1:
        array = np.repeat(array, 3, axis=-1)
    if array.dtype != np.uint8:
        array = np.clip(array * (255 if array.max() <= 1.0 else 1), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(array)


class _Window:
    """The pygame window: the scene scaled up, a status panel below, prompts over the scene."""

    PANEL = 64

    def __init__(self, width: int, caption: str) -> None:
        self.width = int(width)
        self.caption = caption
        self.surface: pygame.Surface | None = None
        self.scene_size = (self.width, self.width // 2)
        pygame.display.init()
        pygame.font.init()
        self.font = pygame.font.Font(None, 26)
        self.big = pygame.font.Font(None, 44)

    def _ensure(self, frame: np.ndarray | None) -> None:
        if frame is not None:
            h, w = frame.shape[:2]
            size = (self.width, max(1, round(self.width * h / w)))
        else:
            size = self.scene_size
        if self.surface is None or size != self.scene_size:
            self.scene_size = size
            self.surface = pygame.display.set_mode((size[0], size[1] + self.PANEL))
        pygame.display.set_caption(self.caption)  # highway-env's viewers rename the window

    def show(
        self,
        frame: np.ndarray | None,
        status: Sequence[str],
        *,
        prompt: Sequence[str] = (),
        controls: tuple[float, float] | None = None,
    ) -> None:
        self._ensure(frame)
        surface = self.surface
        surface.fill((20, 20, 20))
        if frame is not None:
            scene = pygame.surfarray.make_surface(frame.swapaxes(0, 1))
            surface.blit(pygame.transform.scale(scene, self.scene_size), (0, 0))
        y = self.scene_size[1] + 6
        for line in status[:2]:
            surface.blit(self.font.render(line, True, (235, 235, 235)), (10, y))
            y += 26
        if controls is not None:
            self._bars(controls)
        if prompt:
            shade = pygame.Surface(self.scene_size, pygame.SRCALPHA)
            shade.fill((0, 0, 0, 150))
            surface.blit(shade, (0, 0))
            y = max(10, self.scene_size[1] // 2 - 24 * len(prompt))
            for i, line in enumerate(prompt):
                font = self.big if i == 0 else self.font
                text = font.render(line, True, (255, 230, 120) if i == 0 else (240, 240, 240))
                surface.blit(text, ((self.scene_size[0] - text.get_width()) // 2, y))
                y += text.get_height() + 8
        pygame.display.flip()

    def _bars(self, controls: tuple[float, float]) -> None:
        """Two centred bars at the panel's right: acceleration (vertical), steering."""
        accel, steer = controls
        x0, y0 = self.scene_size[0] - 150, self.scene_size[1] + 8
        pygame.draw.rect(self.surface, (70, 70, 70), (x0, y0 + 20, 120, 8))
        left = x0 + 60 + min(0.0, steer * 60)
        pygame.draw.rect(self.surface, (120, 200, 255), (left, y0 + 20, abs(steer * 60), 8))
        bx = x0 + 130
        pygame.draw.rect(self.surface, (70, 70, 70), (bx, y0, 8, 48))
        color = (120, 230, 120) if accel >= 0 else (240, 110, 110)
        top = y0 + 24 - max(0.0, accel * 24)
        pygame.draw.rect(self.surface, color, (bx, top, 8, abs(accel * 24)))


class HumanRecorder:
    """Record a person's demonstrations of a continuous-action highway-env env.

    Args:
        env: an unbatched (or batch ``[1]``) torchrl env wrapping a highway-env env with
            ``ContinuousAction`` in this process (``GymEnv``, possibly in a ``TransformedEnv``
            with the task's transforms): each step written is its ``env.step`` output, as
            ``env.rollout`` gives it, plus ``mode`` and ``episode_seed``.
        mode_names: the modes the person can choose from (label ``i`` is ``mode_names[i]``).
        seed: the reset seed of the first demonstration; attempt ``k`` (kept or not) resets
            with ``seed + k``, stored as ``episode_seed``, so a demo's scene can be replayed.
        fps: env steps per second; ``None``: the env's ``policy_frequency`` (10 Hz for the
            driving tasks), else 10.
        realtime: wait for the clock (a person drives); ``False`` runs as fast as possible
            (tests, scripted input).
        max_steps: cut a demonstration after this many steps (``None``: when the env ends it).
        steer, accel: the ramps of the steering and the acceleration (:class:`Ramp`).
        allow_failed: allow keeping a demonstration that ended in a crash or off the road.
        countdown_s: seconds between choosing the mode and the first step.
        window_width: width of the window in pixels (the height follows the frame).
        frame_key: where the frame shown is in the step's ``next`` (``None``: ``"pixels"`` if
            the env has it, else ``env.render()`` of an ``rgb_array`` env).
        events: the event source, called once per frame (default ``pygame.event.get``); tests
            inject scripted events through it.
        gamepad: use the first gamepad found (``pygame.joystick``).
        keys: the keys of each step to store (``None``: all; e.g. :data:`DRIVING_KEYS`);
            ``mode`` and ``episode_seed`` are always added.

    Example:
        >>> import gymnasium as gym
        >>> from torchrl.envs import GymWrapper
        >>> from infogail_trl.data import DemoWriter
        >>> from infogail_trl.recording import HumanRecorder
        >>> env = GymWrapper(gym.make("highway-fast-v0", render_mode="rgb_array",
        ...                           config={"action": {"type": "ContinuousAction"}}))
        >>> recorder = HumanRecorder(env, mode_names=["left", "right"])
        >>> recorder.layout
        ('acceleration', 'steering')
        >>> with DemoWriter("me.mcap", metadata={"mode_names": ["left", "right"]}) as writer:
        ...     session = recorder.record(writer, episodes=4)  # doctest: +SKIP
    """

    def __init__(
        self,
        env: EnvBase,
        *,
        mode_names: Sequence[str],
        seed: int = 0,
        fps: float | None = None,
        realtime: bool = True,
        max_steps: int | None = None,
        steer: Ramp = STEER_RAMP,
        accel: Ramp = ACCEL_RAMP,
        allow_failed: bool = False,
        countdown_s: float = 1.5,
        window_width: int = 800,
        frame_key: str | tuple[str, ...] | None = None,
        events: EventSource | None = None,
        gamepad: bool = True,
        keys: Sequence[NestedKey] | None = None,
    ) -> None:
        if not isinstance(env, EnvBase):
            raise TypeError(f"HumanRecorder: env must be a torchrl EnvBase, got {type(env)}")
        if env.batch_size.numel() != 1 or len(env.batch_size) > 1:
            raise ValueError(
                f"HumanRecorder: expected an unbatched env (batch [] or [1]), got batch "
                f"{list(env.batch_size)}"
            )
        mode_names = [str(m) for m in mode_names]
        if not 1 <= len(mode_names) <= 9:
            raise ValueError(f"HumanRecorder: expected 1 to 9 mode names, got {mode_names!r}")
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"HumanRecorder: max_steps must be >= 1 or None, got {max_steps!r}")
        if fps is not None and not fps > 0:
            raise ValueError(f"HumanRecorder: fps must be > 0 or None, got {fps!r}")
        self.env = env
        self.unwrapped = _gym_unwrapped(env)
        config = getattr(self.unwrapped, "config", {}) or {}
        if config.get("manual_control"):
            raise ValueError(
                "HumanRecorder: the env has manual_control=True, which makes highway-env ignore "
                "the actions given to step(); expected manual_control=False"
            )
        self.action_spec = env.full_action_spec[env.action_key]
        self.layout = _action_layout(self.unwrapped, self.action_spec.shape)
        self.mode_names = mode_names
        self.seed = int(seed)
        self.fps = float(fps or config.get("policy_frequency") or 10)
        self.realtime = bool(realtime)
        self.max_steps = max_steps
        self.allow_failed = bool(allow_failed)
        self.countdown_frames = max(0, round(countdown_s * self.fps))
        self.window_width = int(window_width)
        self.frame_key = frame_key
        self._events = events if events is not None else pygame.event.get
        self.gamepad = bool(gamepad)
        self.keys = None if keys is None else [k if isinstance(k, str) else tuple(k) for k in keys]
        self.input = DriverInput(steer=steer, accel=accel)
        self._window: _Window | None = None
        self._clock = pygame.time.Clock()
        self._horizon = max_steps or self._env_horizon(config)

    @staticmethod
    def _env_horizon(config: dict) -> int | None:
        duration, freq = config.get("duration"), config.get("policy_frequency")
        if isinstance(duration, (int, float)) and isinstance(freq, (int, float)) and freq > 0:
            return int(round(duration * freq))
        return None

    # ------------------------------------------------------------------ helpers
    def _tick(self) -> None:
        if self.realtime:
            self._clock.tick(self.fps)

    def _poll(self) -> list[pygame.event.Event]:
        """This frame's events; every one reaches the driver input; a window close quits."""
        events = list(self._events())
        for event in events:
            if event.type == pygame.QUIT:
                raise _Quit
            self.input.handle_event(event)
        return events

    @staticmethod
    def _keys(events: Iterable[pygame.event.Event]) -> list[int]:
        return [e.key for e in events if e.type == pygame.KEYDOWN]

    @staticmethod
    def _buttons(events: Iterable[pygame.event.Event]) -> list[int]:
        return [e.button for e in events if e.type == pygame.JOYBUTTONDOWN]

    def _frame(self, td: TensorDictBase) -> np.ndarray | None:
        if self.frame_key is not None:
            return _hwc_frame(td.get(self.frame_key))
        if "pixels" in td.keys():
            return _hwc_frame(td.get("pixels"))
        if getattr(self.unwrapped, "render_mode", None) == "rgb_array":
            frame = self.unwrapped.render()
            self.unwrapped.enable_auto_render = False  # no extra renders in the next step
            return _hwc_frame(frame)
        return None

    def _speed(self) -> float | None:
        vehicle = getattr(self.unwrapped, "vehicle", None)
        speed = getattr(vehicle, "speed", None)
        return None if speed is None else float(speed)

    def _status(self, session: HumanSession, episodes: int, mode: int | None, t: int) -> list[str]:
        speed = self._speed()
        speed_text = "-" if speed is None else f"{speed:5.1f} m/s ({speed * 3.6:3.0f} km/h)"
        mode_text = "-" if mode is None else f"{mode + 1} {self.mode_names[mode]}"
        horizon = f"/{self._horizon}" if self._horizon else ""
        return [
            f"speed {speed_text}    mode {mode_text}    step {t}{horizon}",
            f"kept {session.total_kept}/{episodes}    discarded {session.discarded}",
        ]

    def _show(self, td, session, episodes, mode, t, *, prompt=(), controls=None) -> None:
        self._window.show(
            self._frame(td),
            self._status(session, episodes, mode, t),
            prompt=prompt,
            controls=controls,
        )

    def _reset(self, seed: int) -> TensorDictBase:
        # as the scripted experts' recorder does: an episode_seed means the same scene there
        self.env.set_seed(seed)
        td = self.env.reset()
        self.input.reset()
        return td

    def _action(self, acceleration: float, steering: float) -> torch.Tensor:
        values = {"acceleration": acceleration, "steering": steering}
        applied = np.array([values[name] for name in self.layout], dtype=np.float32)
        return torch.from_numpy(applied).reshape(self.action_spec.shape)

    # ------------------------------------------------------------------ phases
    def _choose_mode(self, td, session, episodes) -> int:
        counts = "   ".join(
            f"{i + 1}: {name} ({session.kept.get(i, 0)})" for i, name in enumerate(self.mode_names)
        )
        prompt = [
            f"Demonstration {session.total_kept + 1} of {episodes}: which mode?",
            counts,
            "press the mode's number (gamepad: button = mode - 1);  Esc / Q: quit",
        ]
        while True:
            events = self._poll()
            for key in self._keys(events):
                if key in (pygame.K_ESCAPE, pygame.K_q):
                    raise _Quit
                for base in (pygame.K_1, pygame.K_KP1):
                    if 0 <= key - base < len(self.mode_names):
                        return key - base
            for button in self._buttons(events):
                if button < len(self.mode_names):
                    return button
            self._show(td, session, episodes, None, 0, prompt=prompt)
            self._tick()

    def _countdown(self, td, session, episodes, mode) -> bool:
        """Show the scene before the start; False: the person cancelled (Esc)."""
        for remaining in range(self.countdown_frames, 0, -1):
            if pygame.K_ESCAPE in self._keys(self._poll()):
                return False
            seconds = math.ceil(remaining / self.fps)
            prompt = [
                f"{self.mode_names[mode]}: go in {seconds}",
                "arrows / WASD drive, Esc aborts",
            ]
            self._show(td, session, episodes, mode, 0, prompt=prompt)
            self._tick()
        return True

    def _drive(self, writer, td, session, episodes, mode, episode_seed):
        """Drive one demonstration into ``writer``; (steps, how it ended, the last state)."""
        t = 0
        while self.max_steps is None or t < self.max_steps:
            if pygame.K_ESCAPE in self._keys(self._poll()):
                return t, "abandoned", td
            acceleration, steering = self.input.step()
            td.set(self.env.action_key, self._action(acceleration, steering))
            out = self.env.step(td)
            step = out.copy() if self.keys is None else out.select(*self.keys, strict=True)
            step.set("mode", torch.full(out.batch_size, mode, dtype=torch.long))
            step.set("episode_seed", torch.full(out.batch_size, episode_seed, dtype=torch.long))
            writer.add_step(step)
            t += 1
            nxt = out.get("next")
            self._show(nxt, session, episodes, mode, t, controls=(acceleration, steering))
            if bool(nxt.get("done").any()):
                failed = bool(nxt.get("terminated").any()) if "terminated" in nxt.keys() else False
                return t, self._failure() if failed else "time up", nxt
            td = step_mdp(out, exclude_action=True)
            self._tick()
        return t, "time up", td

    def _failure(self) -> str:
        vehicle = getattr(self.unwrapped, "vehicle", None)
        if getattr(vehicle, "crashed", False):
            return "crashed"
        if vehicle is not None and not getattr(vehicle, "on_road", True):
            return "off the road"
        return "failed"

    def _review(self, td, session, episodes, mode, steps, ended) -> bool:
        """Ask keep or discard; True: keep."""
        failed = ended not in ("time up",)
        if failed and not self.allow_failed:
            prompt = [f"{ended} after {steps} steps: not kept", "press any key to go on"]
        else:
            prompt = [
                f"{ended} after {steps} steps: keep this demonstration?",
                "Enter / K / Space: keep      Backspace / D / Delete: discard",
            ]
        while True:
            events = self._poll()
            keys, buttons = self._keys(events), self._buttons(events)
            if failed and not self.allow_failed:
                if keys or buttons:
                    return False
            else:
                for key in keys:
                    if key in (pygame.K_RETURN, pygame.K_KP_ENTER, pygame.K_k, pygame.K_SPACE):
                        return True
                    if key in (pygame.K_BACKSPACE, pygame.K_d, pygame.K_DELETE):
                        return False
                if 0 in buttons:
                    return True
                if 1 in buttons:
                    return False
            self._show(td, session, episodes, mode, steps, prompt=prompt)
            self._tick()

    # ------------------------------------------------------------------ session
    def record(self, writer: DemoWriter, *, episodes: int) -> HumanSession:
        """Record until ``episodes`` demonstrations are kept or the person quits.

        Each kept demonstration is committed to ``writer`` at once (a session that ends early
        keeps them); one in progress or discarded is dropped (``discard_episode``).
        """
        if episodes < 1:
            raise ValueError(f"HumanRecorder.record: episodes must be >= 1, got {episodes!r}")
        session = HumanSession(kept={i: 0 for i in range(len(self.mode_names))})
        self._window = _Window(self.window_width, "infogail-trl: human demonstrations")
        if self.gamepad:
            pygame.joystick.init()
            if pygame.joystick.get_count() > 0 and self.input.joystick is None:
                self.input.joystick = pygame.joystick.Joystick(0)
        attempt = 0
        try:
            while session.total_kept < episodes:
                episode_seed = self.seed + attempt
                attempt += 1
                td = self._reset(episode_seed)
                mode = self._choose_mode(td, session, episodes)
                if not self._countdown(td, session, episodes, mode):
                    continue
                writer.begin_episode(mode=mode)
                try:
                    steps, ended, last = self._drive(
                        writer, td, session, episodes, mode, episode_seed
                    )
                    keep = steps > 0 and ended != "abandoned"
                    if keep:
                        keep = self._review(last, session, episodes, mode, steps, ended)
                except BaseException:
                    writer.discard_episode("the session ended during this demonstration")
                    raise
                if keep:
                    writer.end_episode()
                    session.kept[mode] += 1
                else:
                    writer.discard_episode(f"discarded by the person ({ended})")
                    session.discarded += 1
        except (_Quit, KeyboardInterrupt):
            session.quit = True
        finally:
            if self._window is not None:
                pygame.display.quit()
                self._window = None
        return session


_DRIVING = ("pass", "turn", "traffic")


def _driving_name(env_id: str) -> str | None:
    """``"pass"`` for ``"pass"`` or ``"infogail_trl/Pass-v0"`` (likewise turn, traffic)."""
    if env_id in _DRIVING:
        return env_id
    for name in _DRIVING:
        if env_id == f"infogail_trl/{name.capitalize()}-v0":
            return name
    return None


def _driving_mode_names(name: str) -> tuple[str, ...]:
    from infogail_trl.tasks import driving

    task = {"pass": driving.PassTask, "turn": driving.TurnTask, "traffic": driving.TrafficTask}
    return tuple(task[name].mode_names)


def _driving_env(
    name: str,
    *,
    horizon: int | None,
    width: int,
    height: int,
    small_size: int,
    env_config: dict | None,
) -> tuple[EnvBase, dict[str, Any]]:
    """The task's torchrl env (``make_driving_env``) and its ``env_config`` metadata."""
    from infogail_trl.envs.driving import GYM_IDS
    from infogail_trl.tasks.driving import FREQUENCY, make_driving_env

    config = dict(env_config or {})
    config["observation"] = {
        **dict(config.get("observation") or {}),
        "width": width,
        "height": height,
    }
    if horizon is not None:
        if horizon < 1:
            raise ValueError(f"record_human: horizon must be >= 1, got {horizon!r}")
        config["duration"] = horizon / FREQUENCY
    env = make_driving_env(name, config=config, small_size=small_size)
    return env, {"gym_id": GYM_IDS[name], "config": config, "small_size": small_size}


def _gym_env(gym_id: str, *, env_config: dict | None) -> EnvBase:
    """``GymWrapper(gym.make(gym_id, render_mode="rgb_array", config=env_config))``."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-v0 & co)
    from torchrl.envs import GymWrapper

    import infogail_trl.envs  # noqa: F401  (registers the project's gymnasium ids)

    kwargs: dict[str, Any] = {"render_mode": "rgb_array"}
    if env_config:
        kwargs["config"] = dict(env_config)
    try:
        gym_env = gym.make(gym_id, **kwargs)
    except gym.error.Error as err:
        raise ValueError(
            f"record_human: cannot make gymnasium env {gym_id!r} ({err}); expected a "
            f"continuous-action highway-env id, or one of {list(_DRIVING)}"
        ) from None
    return GymWrapper(gym_env)


def record_human(
    env_id: str,
    out: str | os.PathLike[str],
    *,
    episodes: int,
    mode_names: Sequence[str] | None = None,
    seed: int = 0,
    horizon: int | None = None,
    width: int = 200,
    height: int = 110,
    small_size: int = 50,
    env_config: dict | None = None,
    make_env: Callable[[], EnvBase] | None = None,
    keys: Sequence[NestedKey] | None = None,
    overwrite: bool = False,
    compression: Compression = "auto",
    fsync: bool = True,
    **recorder_options: Any,
) -> tuple[Path, HumanSession]:
    """Record a person's demonstrations of ``env_id`` into the MCAP file ``out``.

    Args:
        env_id: ``"pass"``, ``"turn"``, ``"traffic"`` (the driving tasks; their gymnasium ids
            work too) or the gymnasium id of another highway-env env with ``ContinuousAction``.
        out: the ``.mcap`` file to write (in place, one committed episode per kept
            demonstration, synced to disk with ``fsync``).
        episodes: demonstrations to keep (the session stops there, or when the person quits).
        mode_names: the modes offered; default: the driving task's (``pass``: left, right;
            ``turn``: inner, outer; ``traffic``: any); required for other envs.
        seed: reset seed of the first demonstration (see :class:`HumanRecorder`).
        horizon: steps per demonstration (driving tasks; ``None``: the scenario's duration,
            100 steps for pass and turn, 500 for traffic).
        width, height, small_size: the driving frame ``pixels`` ``[3, height, width]`` and
            the side of ``pixels_small``, as the scripted-expert recorder's options (train with
            the same sizes).
        env_config: highway-env config overrides (the driving scenario's, or the env's).
        make_env: ``make_env() -> EnvBase``, another env to drive (unbatched, in-process
            ``GymEnv`` with any transforms); default: the driving task's env
            (``infogail_trl.tasks.driving.make_driving_env``), else
            ``GymWrapper(gymnasium.make(env_id, render_mode="rgb_array", config=env_config))``.
        keys: the keys stored per step (default: :data:`DRIVING_KEYS` for the driving tasks,
            the same as the scripted experts' files; all keys for other envs).
        overwrite: replace an existing ``out``.
        compression: the file's chunk compression (``DemoWriter``'s).
        **recorder_options: passed to :class:`HumanRecorder` (``fps``, ``realtime``,
            ``max_steps``, ``steer``, ``accel``, ``allow_failed``, ``countdown_s``,
            ``window_width``, ``events``, ``gamepad``, ``frame_key``).

    Returns:
        the file's path and the :class:`HumanSession`.

    Example:
        >>> from infogail_trl.recording import record_human
        >>> path, session = record_human("pass", "my_pass.mcap", episodes=20)  # doctest: +SKIP
        >>> session.kept  # doctest: +SKIP
        {0: 10, 1: 10}
    """
    env_id = str(env_id)
    name = _driving_name(env_id)
    if mode_names is None:
        if name is None:
            raise ValueError(
                f"record_human: mode_names is required for env {env_id!r} (the driving tasks "
                f"{list(_DRIVING)} have defaults)"
            )
        mode_names = _driving_mode_names(name)
    if episodes < 1:
        raise ValueError(f"record_human: episodes must be >= 1, got {episodes!r}")
    path = Path(out)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")
    env_meta: dict[str, Any] | None = None
    if make_env is not None:
        env = make_env()
    elif name is not None:
        env, env_meta = _driving_env(
            name,
            horizon=horizon,
            width=width,
            height=height,
            small_size=small_size,
            env_config=env_config,
        )
        keys = DRIVING_KEYS if keys is None else keys
    else:
        env = _gym_env(env_id, env_config=env_config)
    try:
        recorder = HumanRecorder(
            env, mode_names=mode_names, seed=seed, keys=keys, **recorder_options
        )
        if env_meta is None:
            env_meta = _json_safe(dict(getattr(recorder.unwrapped, "config", None) or {}))
        options = {
            k: v for k, v in recorder_options.items() if isinstance(v, (int, float, str, bool))
        }
        if name is not None:
            options.update(horizon=horizon, width=width, height=height, small_size=small_size)
        metadata = {
            "env_id": name or env_id,
            "env_config": _json_safe(env_meta),
            "seed": int(seed),
            "expert": {
                "name": "human",
                "input": "keyboard/gamepad",
                "fps": recorder.fps,
                "steer_ramp": dataclasses.asdict(recorder.input.steer_ramp),
                "accel_ramp": dataclasses.asdict(recorder.input.accel_ramp),
                "action_layout": list(recorder.layout),
                "allow_failed": recorder.allow_failed,
            },
            "mode_names": list(recorder.mode_names),
            "recorder": {
                "env": name or env_id,
                "kind": "human",
                "config": _json_safe({"episodes": episodes, "seed": seed, **options}),
            },
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        with DemoWriter(
            path, metadata=metadata, compression=compression, overwrite=overwrite, fsync=fsync
        ) as writer:
            session = recorder.record(writer, episodes=episodes)
    finally:
        env.close()
    return path, session


def record_human_with_options(
    env: str,
    out: str | os.PathLike[str],
    options: Mapping[str, Any],
    *,
    overwrite: bool = False,
    compression: Compression = "auto",
    **recorder_options: Any,
) -> tuple[Path, HumanSession]:
    """:func:`record_human` with the scripted-expert recorder's options (``infogail-record``).

    ``options`` are the driving recorder's settings (``episodes_per_mode``, ``horizon``,
    ``seed``, ``width``, ``height``, ``small_size``, ``config``: the JSON overrides, whose
    ``"scenario"`` part configures the env; ``labels`` must be ``"executed"``); the person
    records ``episodes_per_mode`` times the number of modes, and may stop earlier.

    Example:
        >>> from infogail_trl.recording.human import record_human_with_options
        >>> record_human_with_options("pass", "me.mcap", {"episodes_per_mode": 5})  # doctest: +SKIP
    """
    options = dict(options)
    name = _driving_name(str(env))
    mode_names = recorder_options.pop("mode_names", None)
    if mode_names is None:
        if name is None:
            raise ValueError(
                f"record_human_with_options: env {env!r} is not a driving task "
                f"({list(_DRIVING)}); pass mode_names"
            )
        mode_names = _driving_mode_names(name)
    per_mode = int(options.pop("episodes_per_mode", 10))
    labels = options.pop("labels", "executed")
    if labels != "executed":
        raise ValueError(
            f"record_human_with_options: labels={labels!r}: a person's recording holds the "
            "executed actions only (labels='executed'); 'intended' is the scripted experts'"
        )
    overrides = options.pop("config", None) or "{}"
    parsed = json.loads(overrides) if isinstance(overrides, str) else dict(overrides)
    if not isinstance(parsed, dict):
        raise ValueError(
            f"record_human_with_options: config must be a JSON object, got {overrides!r}"
        )
    known = {"horizon", "seed", "width", "height", "small_size"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise TypeError(
            f"record_human_with_options: unknown option(s) {unknown}; known: "
            f"{sorted(known | {'episodes_per_mode', 'config', 'labels'})}"
        )
    return record_human(
        env,
        out,
        episodes=per_mode * len(mode_names),
        mode_names=mode_names,
        env_config=parsed.get("scenario") or None,
        overwrite=overwrite,
        compression=compression,
        **options,
        **recorder_options,
    )

"""Scripted-expert recorders: run an expert in its env and write the episodes to MCAP.

A :class:`Recorder` names an env, declares its options (which become ``infogail-record``
flags), builds the file metadata from them and writes the episodes into a
:class:`~infogail_trl.data.DemoWriter`. ``circles`` is registered here; another env with an expert
is added with :func:`register_recorder`.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from infogail_trl.data import format as fmt
from infogail_trl.data._scan import tail_is_complete
from infogail_trl.data.errors import DemoTruncatedError
from infogail_trl.data.info import read_demo_metadata
from infogail_trl.data.writer import Compression, DemoWriter

__all__ = [
    "Recorder",
    "RecorderOption",
    "available_recorders",
    "ensure_circles_demos",
    "get_recorder",
    "record_demos",
    "register_recorder",
]


@dataclass(frozen=True)
class RecorderOption:
    """One recorder setting: ``name`` (a Python identifier; flag ``--name-with-dashes``)."""

    name: str
    type: type
    default: Any
    help: str


@dataclass(frozen=True)
class Recorder:
    """How to record one env's expert.

    Args:
        env_id: the name used by ``infogail-record --env`` and stored as metadata ``env_id``.
        description: one line for ``--help``.
        options: the settings, with defaults.
        metadata: ``metadata(**config) -> dict``, the file metadata (``env_config``, ``seed``,
            ``expert``, ``mode_names``, ...); ``env_id`` and ``recorder`` are added.
        record: ``record(writer, **config)``, writes the episodes.
    """

    env_id: str
    description: str
    options: tuple[RecorderOption, ...]
    metadata: Callable[..., dict[str, Any]]
    record: Callable[..., None]

    def resolve(self, config: dict[str, Any]) -> dict[str, Any]:
        """Fill defaults, reject unknown names, convert each value to its option's type."""
        names = {o.name for o in self.options}
        unknown = sorted(set(config) - names)
        if unknown:
            raise TypeError(
                f"recorder {self.env_id!r}: unknown option(s) {unknown}; known: {sorted(names)}"
            )
        out: dict[str, Any] = {}
        for option in self.options:
            value = config.get(option.name, option.default)
            try:
                out[option.name] = option.type(value)
            except (TypeError, ValueError):
                raise ValueError(
                    f"recorder {self.env_id!r}: option {option.name}={value!r} is not a "
                    f"{option.type.__name__}"
                ) from None
        return out


_RECORDERS: dict[str, Recorder] = {}


def register_recorder(recorder: Recorder, *, replace: bool = False) -> None:
    """Make ``recorder`` available to :func:`record_demos` and ``infogail-record``."""
    if recorder.env_id in _RECORDERS and not replace:
        raise ValueError(f"a recorder for env {recorder.env_id!r} is already registered")
    _RECORDERS[recorder.env_id] = recorder


def get_recorder(env_id: str) -> Recorder:
    """The recorder registered for ``env_id``."""
    try:
        return _RECORDERS[env_id]
    except KeyError:
        raise ValueError(
            f"no recorder for env {env_id!r}; available: {available_recorders()}"
        ) from None


def available_recorders() -> list[str]:
    """Names of the registered recorders.

    Example:
        >>> from infogail_trl.data import available_recorders
        >>> "circles" in available_recorders()
        True
    """
    return sorted(_RECORDERS)


def record_demos(
    path: str | os.PathLike[str],
    *,
    env: str,
    compression: Compression = "auto",
    chunk_size: int = 1 << 20,
    atomic: bool = False,
    overwrite: bool = False,
    format_version: int = fmt.FORMAT_VERSION,
    **config: Any,
) -> Path:
    """Run the ``env`` recorder and write its demonstrations to ``path``.

    With ``atomic=False`` the file is written in place, episode by episode (a crash keeps the
    finished episodes); with ``atomic=True`` it is written to a temporary file in the same
    folder and renamed into place when complete, so ``path`` never holds a partial file.
    ``format_version`` is the file layout (``DemoWriter``'s).

    Example:
        >>> import tempfile
        >>> from infogail_trl.data import record_demos, demo_info
        >>> path = record_demos(tempfile.mkdtemp() + "/c.mcap", env="circles",
        ...                     episodes_per_mode=1, horizon=8, seed=1)
        >>> demo_info(path).episodes
        3
    """
    recorder = get_recorder(env)
    config = recorder.resolve(config)
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")
    metadata = dict(recorder.metadata(**config))
    metadata["env_id"] = recorder.env_id
    metadata["recorder"] = {"env": recorder.env_id, "config": config}
    if not atomic:
        with DemoWriter(
            path,
            metadata=metadata,
            compression=compression,
            chunk_size=chunk_size,
            overwrite=True,
            format_version=format_version,
        ) as writer:
            recorder.record(writer, **config)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with DemoWriter(
            tmp,
            metadata=metadata,
            compression=compression,
            chunk_size=chunk_size,
            overwrite=True,
            fsync=False,
            format_version=format_version,
        ) as writer:
            recorder.record(writer, **config)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


# ---------------------------------------------------------------------- circles
def _circles_metadata(*, episodes_per_mode: int, horizon: int, speed: float, seed: int):
    from infogail_trl.experts import DEFAULT_CIRCLE_MODES, CirclesExpert

    expert = CirclesExpert(seed=seed)
    return {
        "env_config": {"horizon": horizon, "speed": speed, "start_noise": 0.0},
        "seed": seed,
        "expert": {
            "name": "CirclesExpert",
            "heading_noise": expert.heading_noise,
            "gain": expert.gain,
            "modes": [dataclasses.asdict(m) for m in DEFAULT_CIRCLE_MODES],
            "episodes_per_mode": episodes_per_mode,
        },
        "mode_names": [m.name for m in DEFAULT_CIRCLE_MODES],
    }


def _circles_record(
    writer: DemoWriter, *, episodes_per_mode: int, horizon: int, speed: float, seed: int
) -> None:
    from infogail_trl.experts import collect_circles_demos

    if episodes_per_mode < 1 or horizon < 1 or speed <= 0:
        raise ValueError(
            "circles recorder: episodes_per_mode >= 1, horizon >= 1 and speed > 0 are required, "
            f"got {episodes_per_mode}, {horizon}, {speed}"
        )
    demos = collect_circles_demos(
        episodes_per_mode=episodes_per_mode, horizon=horizon, speed=speed, seed=seed
    )
    for episode in demos.unbind(0):
        writer.write_episode(episode)


register_recorder(
    Recorder(
        env_id="circles",
        description="the three-circles task (CirclesEnv) with the scripted CirclesExpert",
        options=(
            RecorderOption("episodes_per_mode", int, 20, "episodes recorded for each mode"),
            RecorderOption("horizon", int, 128, "steps per episode"),
            RecorderOption("speed", float, 0.02, "distance moved per step"),
            RecorderOption("seed", int, 0, "seed of the env and of the expert's noise"),
        ),
        metadata=_circles_metadata,
        record=_circles_record,
    )
)


def ensure_circles_demos(
    path: str | os.PathLike[str],
    *,
    episodes_per_mode: int,
    horizon: int,
    speed: float,
    seed: int,
    compression: Compression = "auto",
) -> Path:
    """The path of a circles-expert demonstration file with this config, generated if absent.

    A missing file is recorded atomically (temporary file + rename). An existing file is
    reused if its metadata records the same config; otherwise a ``ValueError`` names the
    differing settings (and a truncated file raises ``DemoTruncatedError``): delete the file
    or choose another path.

    Example:
        >>> import tempfile
        >>> from infogail_trl.data import ensure_circles_demos
        >>> path = tempfile.mkdtemp() + "/circles.mcap"
        >>> a = ensure_circles_demos(path, episodes_per_mode=1, horizon=8, speed=0.02, seed=0)
        >>> b = ensure_circles_demos(path, episodes_per_mode=1, horizon=8, speed=0.02, seed=0)
        >>> a == b and a.stat().st_size > 0
        True
    """
    recorder = get_recorder("circles")
    wanted = recorder.resolve(
        {"episodes_per_mode": episodes_per_mode, "horizon": horizon, "speed": speed, "seed": seed}
    )
    path = Path(path)
    if not path.exists():
        return record_demos(path, env="circles", compression=compression, atomic=True, **wanted)
    with open(path, "rb") as f:
        complete = tail_is_complete(f, os.fstat(f.fileno()).st_size)
    if not complete:
        raise DemoTruncatedError(
            path, "is truncated (its writer did not finish); delete it to regenerate it"
        )
    meta = read_demo_metadata(path)
    stored = meta.get("recorder") or {}
    if stored.get("env") != "circles" or stored.get("config") != wanted:
        have = stored.get("config") or {}
        diff = [
            f"{k}: file has {have.get(k)!r}, requested {v!r}"
            for k, v in wanted.items()
            if have.get(k) != v
        ]
        if stored.get("env") != "circles":
            diff.insert(0, f"env: file has {stored.get('env')!r}, requested 'circles'")
        raise ValueError(
            f"{path} was recorded with another config ({'; '.join(diff)}); delete it or use "
            "another path"
        )
    return path

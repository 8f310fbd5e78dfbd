"""The task interface: everything the task-blind pipeline needs to know about one task.

A task is one module under :mod:`infogail_trl.tasks` (``circles`` is the model) defining a
:class:`Task` subclass, plus one config file (``configs/env/<task>.yaml``) whose ``task`` field
is the class's import path, ``"package.module:ClassName"``. :func:`load_task` builds it from that
config: no registry to edit, and ``experiment.py``, the CLI and ``load_run`` never ask which task
it is.

A task provides:

- its env: :meth:`Task.make_base_env` (the batched env of one process), wrapped by
  :meth:`Task.make_env` with the run's :class:`~infogail_trl.transforms.LatentCode` (and any
  other transform the task needs); :meth:`Task.env_factory` gives the picklable
  ``create_env_fn(seed)`` of a collector worker;
- the networks' inputs: :attr:`Task.inputs` (:class:`TaskInputs`: keys, shapes, action dim);
- its expert: :meth:`Task.demo_path` and :meth:`Task.ensure_demos` (recorded on first use), read
  by :meth:`Task.load_demos`;
- whether episodes can end early (:attr:`Task.can_terminate`);
- its evaluation: :meth:`Task.mode_metrics` (which mode each rollout follows, and how
  consistently each code picks one), :meth:`Task.trajectories` (what the run folder keeps of the
  evaluation rollouts), :meth:`Task.figures` and :meth:`Task.compare_figure`.
"""

from __future__ import annotations

import abc
import importlib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv

from infogail_trl.transforms.latent_code import LatentCode

__all__ = ["EnvFactory", "Task", "TaskInputs", "load_task", "make_latent"]


@dataclass(frozen=True)
class TaskInputs:
    """What the four networks read, so that they are built without knowing the task.

    Args:
        action_dim: size of the action vector.
        observation_shape: ``(d,)`` for a vector state, ``(C, H, W)`` for an image or feature map
            (the policy and V read it).
        observation_key: where the policy's (and V's) state is.
        aux_dim: size of an auxiliary vector read by all four networks (0: none).
        aux_key: where it is.
        critic_observation_key, critic_observation_shape: the state D and Q read, when it differs
            from the policy's (e.g. a 50x50 frame under its own key); ``None``: the policy's.

    Example:
        >>> from infogail_trl.tasks import TaskInputs
        >>> inputs = TaskInputs(action_dim=2, observation_shape=(10,))
        >>> inputs.state_kwargs(critic=True)["observation_dim"], inputs.keys()
        (10, ['observation', 'action'])
    """

    action_dim: int
    observation_shape: tuple[int, ...]
    observation_key: NestedKey = "observation"
    aux_dim: int = 0
    aux_key: NestedKey = "aux"
    critic_observation_key: NestedKey | None = None
    critic_observation_shape: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("observation_shape", "critic_observation_shape"):
            shape = getattr(self, name)
            if shape is not None and len(tuple(shape)) not in (1, 3):
                raise ValueError(f"TaskInputs: {name} must be (d,) or (C, H, W), got {shape}")
        if int(self.action_dim) < 1:
            raise ValueError(f"TaskInputs: action_dim must be >= 1, got {self.action_dim}")

    def state_kwargs(self, *, critic: bool) -> dict[str, Any]:
        """The state arguments of the ``make_*`` network builders (D and Q: ``critic=True``)."""
        key, shape = self.observation_key, tuple(self.observation_shape)
        if critic and self.critic_observation_key is not None:
            key = self.critic_observation_key
            shape = tuple(self.critic_observation_shape or shape)
        state: dict[str, Any] = (
            {"observation_dim": int(shape[0])}
            if len(shape) == 1
            else {"observation_shape": tuple(int(s) for s in shape)}
        )
        return {
            **state,
            "observation_key": key,
            "aux_dim": int(self.aux_dim),
            "aux_key": self.aux_key,
        }

    def keys(self) -> list[NestedKey]:
        """Every key the networks read from expert data: states, aux, then ``"action"``."""
        keys: list[NestedKey] = [self.observation_key]
        if self.critic_observation_key is not None and self.critic_observation_key not in keys:
            keys.append(self.critic_observation_key)
        if self.aux_dim:
            keys.append(self.aux_key)
        return [*keys, "action"]


def make_latent(config: Mapping[str, Any], *, seed: int | None = 0) -> LatentCode:
    """The :class:`~infogail_trl.transforms.LatentCode` of a ``latent`` config section.

    Example:
        >>> from infogail_trl.tasks import make_latent
        >>> make_latent({"dim": 3, "prior": "categorical", "probs": None}, seed=0).dim
        3
    """
    probs = config.get("probs", None)
    return LatentCode(
        int(config["dim"]),
        prior=str(config.get("prior", "categorical")),
        probs=list(probs) if probs is not None else None,
        seed=seed,
    )


class Task(abc.ABC):
    """One task: env, network inputs, expert demonstrations, mode metrics and figures.

    Built from its config section (``cfg.env`` as plain containers), which must hold ``task``
    (this class's import path), ``n_envs`` (envs per env batch, i.e. per collector worker) and
    ``horizon`` (the longest episode); ``demos.path`` is the default demo location (relative to
    the run's ``data_root``). Subclasses implement :attr:`inputs`, :meth:`make_base_env`,
    :meth:`ensure_demos` and :meth:`mode_metrics`; the rest has defaults. Instances hold plain
    data only, so they pickle into collector workers.

    Example:
        >>> from infogail_trl.tasks import load_task
        >>> task = load_task({"task": "infogail_trl.tasks.circles:CirclesTask", "name": "circles",
        ...                   "n_envs": 4, "horizon": 16, "speed": 0.02,
        ...                   "demos": {"path": "demos.mcap", "episodes_per_mode": 1, "seed": 0}})
        >>> env = task.make_env(batch_size=2, seed=0, latent=make_latent({"dim": 3}))
        >>> env.rollout(16)["latent"].shape, task.can_terminate
        (torch.Size([2, 16, 3]), False)
    """

    #: Whether episodes can end before ``horizon`` (a crash): the reward must then not pay the
    #: policy to end early (see the trainer's survival offset / absorbing-state options).
    can_terminate: ClassVar[bool] = False
    #: Metrics of :meth:`mode_metrics` shown in ``infogail-eval --table`` after the generic ones.
    summary_metrics: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: Mapping[str, Any]) -> None:
        config = dict(config)
        missing = [k for k in ("n_envs", "horizon") if k not in config]
        if missing:
            raise KeyError(f"{type(self).__name__}: the env config lacks {missing}")
        for key in ("n_envs", "horizon"):
            if int(config[key]) < 1:
                raise ValueError(
                    f"{type(self).__name__}: env.{key} must be >= 1, got {config[key]}"
                )
        self.config = config

    def __repr__(self) -> str:
        name = type(self).__name__
        return f"{name}(name={self.name!r}, n_envs={self.n_envs}, horizon={self.horizon})"

    @property
    def name(self) -> str:
        """The task's name (``env.name``; the class name if absent)."""
        return str(self.config.get("name", type(self).__name__))

    @property
    def n_envs(self) -> int:
        """Envs in one env batch (one collector worker's)."""
        return int(self.config["n_envs"])

    @property
    def horizon(self) -> int:
        """Steps of the longest episode (evaluation rollouts run this long)."""
        return int(self.config["horizon"])

    # ------------------------------------------------------------------ env
    @property
    @abc.abstractmethod
    def inputs(self) -> TaskInputs:
        """What the networks read (keys and shapes) and the action size."""

    @abc.abstractmethod
    def make_base_env(
        self, *, batch_size: int, seed: int, device: torch.device | str | None = None
    ) -> EnvBase:
        """The task's batched env (no latent code), seeded with ``seed``."""

    def make_env(
        self,
        *,
        batch_size: int | None = None,
        seed: int = 0,
        latent: LatentCode,
        device: torch.device | str | None = None,
    ) -> TransformedEnv:
        """The base env with the task's :meth:`transforms`, then the latent code."""
        n = self.n_envs if batch_size is None else int(batch_size)
        base = self.make_base_env(batch_size=n, seed=seed, device=device)
        own = self.transforms()
        return TransformedEnv(base, Compose(*own, latent) if own else latent)

    def transforms(self) -> list[Transform]:
        """The task's own transforms, applied before the latent code (default: none)."""
        return []

    def env_factory(
        self, latent_config: Mapping[str, Any], *, batch_size: int | None = None
    ) -> EnvFactory:
        """The picklable ``create_env_fn(seed)`` of one collector worker (:class:`EnvFactory`)."""
        return EnvFactory(
            task=self,
            latent_config=dict(latent_config),
            batch_size=self.n_envs if batch_size is None else int(batch_size),
        )

    # ------------------------------------------------------------------ demonstrations
    def demo_path(self, *, data_root: str | os.PathLike | None = None) -> Path:
        """Where the expert demonstrations are: ``demos.path``, relative to ``data_root``."""
        demos = self.config.get("demos") or {}
        if "path" not in demos:
            raise KeyError(f"{type(self).__name__}: the env config lacks demos.path")
        path = Path(str(demos["path"]))
        if not path.is_absolute():
            path = Path(data_root if data_root is not None else os.getcwd()) / path
        return path

    @abc.abstractmethod
    def ensure_demos(self, path: Path) -> Path:
        """Record the expert's demonstrations at ``path`` if absent (check them if present)."""

    def demo_keys(self) -> list[NestedKey]:
        """The keys loaded from the demonstrations: the networks' inputs and ``"mode"``."""
        return [*self.inputs.keys(), "mode"]

    def load_demos(self, *, data_root: str | os.PathLike | None = None) -> TensorDictBase:
        """The expert (s, a) pairs (with ``mode`` labels, for evaluation), recorded on first use."""
        from infogail_trl.data import load_demos

        path = self.ensure_demos(self.demo_path(data_root=data_root))
        return load_demos(path, keys=self.demo_keys())

    @property
    def heldout_share(self) -> float:
        """Share of each mode's demonstrations held out of training (``demos.heldout_share``)."""
        share = float((self.config.get("demos") or {}).get("heldout_share", 0.0))
        if not 0.0 <= share < 1.0:
            raise ValueError(
                f"{type(self).__name__}: env.demos.heldout_share must be in [0, 1), got {share}"
            )
        return share

    def split_demos(self, demos: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """``(train, heldout)``: whole demonstrations of each mode held out for evaluation.

        ``demos.heldout_share`` of each mode's demonstrations (by episode, seeded with
        ``demos.split_seed``) form the held-out split, on which the posterior is scored; with a
        share of 0 (the default) both are all the demonstrations.
        """
        share = self.heldout_share
        if share == 0.0:
            return demos, demos
        from infogail_trl.evaluation.mode_classifiers import split_demos

        seed = int((self.config.get("demos") or {}).get("split_seed", 0))
        return split_demos(demos, heldout_share=share, seed=seed)

    # ------------------------------------------------------------------ evaluation
    @abc.abstractmethod
    def mode_metrics(
        self, rollout: TensorDictBase, code_index: torch.Tensor, num_codes: int
    ) -> dict[str, Any]:
        """Scores of per-code rollouts ``[n_traj, T]`` (``code_index`` ``[n_traj]``).

        Must hold ``modes_reproduced`` and ``code_consistency`` (e.g. from
        :func:`~infogail_trl.evaluation.code_mode_metrics` on the mode each rollout followed);
        JSON-serialisable values only.
        """

    def rollout_metrics(self, batch: TensorDictBase) -> dict[str, float]:
        """Scores of a training batch ``[n_envs, T]`` (the policy's own rollouts, sampled
        actions), logged every iteration as ``rollout/<name>``; none by default."""
        return {}

    def trajectories(self, rollout: TensorDictBase) -> dict[str, torch.Tensor]:
        """What the run folder keeps of the evaluation rollouts (``eval_trajectories.pt``)."""
        return {"code_index": rollout.get("code_index")[:, 0]}

    def figures(
        self, trajectories: Mapping[str, torch.Tensor], *, out_dir: Path, label: str
    ) -> list[Path]:
        """The run report's figures of :meth:`trajectories`, written under ``out_dir``."""
        return []

    def compare_figure(
        self,
        *,
        expert: TensorDictBase,
        runs: Sequence[tuple[str, Mapping[str, torch.Tensor]]],
        out: Path,
        expert_per_mode: int = 10,
    ) -> Path:
        """One figure: the expert, then each run's :meth:`trajectories` (``(title, saved)``)."""
        raise NotImplementedError(f"{type(self).__name__}: this task draws no comparison figure")


@dataclass(frozen=True)
class EnvFactory:
    """``create_env_fn(seed)``: one worker's env and its own ``LatentCode``, both seeded by seed.

    Picklable (a task holds plain data), so collector workers build their envs in their own
    process: worker ``i`` is given ``seed + i``. ``TransformedEnv.set_seed`` seeds only the base
    env, never transforms, hence the code's seed comes from here.

    Example:
        >>> import pickle
        >>> from infogail_trl.tasks import load_task
        >>> task = load_task({"task": "infogail_trl.tasks.circles:CirclesTask", "n_envs": 2,
        ...                   "horizon": 8, "speed": 0.02})
        >>> make_env = pickle.loads(pickle.dumps(task.env_factory({"dim": 3})))
        >>> a, b = make_env(1).reset()["latent"], make_env(1).reset()["latent"]
        >>> bool((a == b).all()), tuple(a.shape)
        (True, (2, 3))
    """

    task: Task
    latent_config: Mapping[str, Any]
    batch_size: int

    def __call__(
        self, seed: int = 0, *, device: torch.device | str | None = None
    ) -> TransformedEnv:
        latent = make_latent(self.latent_config, seed=seed)
        return self.task.make_env(
            batch_size=self.batch_size, seed=seed, latent=latent, device=device
        )


def load_task(config: Mapping[str, Any]) -> Task:
    """The task of an env config section: ``config["task"]`` is ``"module:ClassName"``.

    Example:
        >>> from infogail_trl.tasks import load_task
        >>> load_task({"task": "infogail_trl.tasks.circles:CirclesTask", "n_envs": 2,
        ...            "horizon": 8})
        CirclesTask(name='CirclesTask', n_envs=2, horizon=8)
    """
    spec = config.get("task")
    if not isinstance(spec, str) or spec.count(":") != 1:
        raise ValueError(
            "config: env.task must be the task class's import path 'package.module:ClassName' "
            f"(e.g. 'infogail_trl.tasks.circles:CirclesTask'), got {spec!r}; a run folder "
            "written before tasks were modules lacks it: add it to its config.yaml"
        )
    module_name, _, attr = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(
            f"config: env.task={spec!r}: cannot import {module_name!r}: {err}"
        ) from err
    cls = getattr(module, attr, None)
    if not (isinstance(cls, type) and issubclass(cls, Task)):
        raise ValueError(
            f"config: env.task={spec!r}: {module_name}.{attr} is not a Task subclass "
            f"(infogail_trl.tasks.Task), got {cls!r}"
        )
    return cls(config)

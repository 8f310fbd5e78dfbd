"""Planning the reproduction: per task its rows (:data:`TASK_PLANS`), per run its config
(``experiment=<task>[_<algo>] profile=<profile> seed=<N>``), folder and evaluation stages."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from infogail_trl._atomic import atomic_write_text
from infogail_trl.cli.train import RESUME_MUTABLE, config_differences
from infogail_trl.experiment import compose_config

__all__ = [
    "ALGOS",
    "DEFAULT_PROGRESS_POINTS",
    "PROFILES",
    "ROWS",
    "TABLE2_ROWS",
    "TASKS",
    "TASK_PLANS",
    "PlannedRun",
    "ReproduceError",
    "TaskPlan",
    "compose_run_config",
    "experiment_name",
    "plan_runs",
    "progress_points",
]

#: In the order of every table: the method, then its two baselines (pass, turn).
ALGOS = ("infogail", "gail", "bc")
#: Table 2's trained rows (traffic): experiment ``traffic[_<row>]``; the expert row is measured.
TABLE2_ROWS = ("infogail", "no_wgan", "no_ra", "no_rb", "gail", "bc")


@dataclass(frozen=True)
class TaskPlan:
    """What the reproduction trains and writes for one task.

    ``rows``: the runs per seed, experiment ``<task>`` (``infogail``) or ``<task>_<row>``;
    ``staged``: rows evaluated in stages (the training-progress figure); ``table``: its
    section of results.md, ``"table1"`` (modes, Table 1) or ``"table2"`` (distance, Table 2).
    """

    rows: tuple[str, ...]
    staged: tuple[str, ...] = ()
    table: str = "table1"


TASK_PLANS: dict[str, TaskPlan] = {
    "pass": TaskPlan(ALGOS, staged=("infogail",)),
    "turn": TaskPlan(ALGOS, staged=("infogail",)),
    "traffic": TaskPlan(TABLE2_ROWS, table="table2"),
}
TASKS = tuple(TASK_PLANS)
#: Every row of any task (``--algos``).
ROWS = tuple(dict.fromkeys(r for plan in TASK_PLANS.values() for r in plan.rows))
PROFILES = ("quick", "cpu", "faithful")


class ReproduceError(RuntimeError):
    """An output folder or run folder that this command must not reuse as it is."""


# ------------------------------------------------------------------------------ configs
def experiment_name(task: str, algo: str) -> str:
    """The hydra experiment preset of ``task`` and ``algo`` (``configs/experiment/``).

    Example:
        >>> experiment_name("pass", "infogail"), experiment_name("traffic", "no_ra")
        ('pass', 'traffic_no_ra')
    """
    if task not in TASK_PLANS:
        raise ValueError(f"experiment_name: unknown task {task!r}; known: {TASKS}")
    rows = TASK_PLANS[task].rows
    if algo not in rows:
        raise ValueError(f"experiment_name: {task} has no row {algo!r}; known: {rows}")
    return task if algo == "infogail" else f"{task}_{algo}"


def _quote(value: str) -> str:
    """A hydra override value holding any path (quoted, quotes and backslashes escaped)."""
    return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"


def _overrides(
    task: str, algo: str, *, profile: str, seed: int, data_root: str | os.PathLike
) -> list[str]:
    return [
        f"experiment={experiment_name(task, algo)}",
        f"profile={profile}",
        f"seed={int(seed)}",
        f"data_root={_quote(str(Path(data_root).resolve()))}",
    ]


def compose_run_config(
    task: str,
    algo: str,
    *,
    profile: str,
    seed: int,
    data_root: str | os.PathLike,
    overrides: Sequence[str] = (),
) -> DictConfig:
    """The config ``infogail-train experiment=<task>[_<algo>] profile=<profile> seed=<seed>``
    composes, with ``data_root`` (absolute) and any further hydra ``overrides``.

    Example:
        >>> cfg = compose_run_config("pass", "gail", profile="quick", seed=1, data_root=".")
        >>> cfg.name, cfg.seed, cfg.trainer.lambda_info, cfg.profile_name
        ('pass_gail', 1, 0.0, 'quick')
    """
    if profile not in PROFILES:
        raise ValueError(f"compose_run_config: unknown profile {profile!r}; known: {PROFILES}")
    return compose_config(
        *_overrides(task, algo, profile=profile, seed=seed, data_root=data_root), *overrides
    )


#: InfoGAIL's evaluation points by default (BC init, two between, the end): `--progress-points`
DEFAULT_PROGRESS_POINTS = 4


def progress_points(iterations: int, *, points: int) -> list[int]:
    """The iterations after which an InfoGAIL run is evaluated: 0 (its BC initialisation),
    evenly spaced ones and ``iterations`` (``points`` of them, fewer where they coincide);
    ``points=1``: the end only.

    Example:
        >>> progress_points(60, points=4), progress_points(2, points=4)
        ([0, 20, 40, 60], [0, 1, 2])
        >>> progress_points(9, points=1)
        [9]
    """
    if int(points) < 1 or int(iterations) < 0:
        raise ValueError(
            f"progress_points: points >= 1 and iterations >= 0 are needed, got {points}, "
            f"{iterations}"
        )
    if points == 1 or iterations == 0:
        return [int(iterations)]
    return sorted({round(i * iterations / (points - 1)) for i in range(points)})


# ------------------------------------------------------------------------------ runs
def read_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def write_json(path: Path, value: Any) -> None:
    atomic_write_text(path, json.dumps(value, indent=2) + "\n")


@dataclass
class PlannedRun:
    """One run of the reproduction: its task, algorithm, seed, folder, config and stages.

    ``stages`` are the iterations after which it is evaluated (:func:`progress_points`; one
    for GAIL and BC: the end). ``overrides`` are the hydra overrides that compose ``config``.
    """

    task: str
    algo: str
    seed: int
    run_dir: Path
    config: DictConfig
    overrides: list[str]
    stages: list[int] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"{self.task}_{self.algo} seed{self.seed}"

    @property
    def adversarial(self) -> bool:
        return bool(self.config.algo.get("adversarial", True))

    @property
    def iterations(self) -> int:
        return int(self.config.trainer.iterations) if self.adversarial else 0

    @property
    def command(self) -> str:
        """The ``infogail-train`` command of the same config (one straight run, no stages)."""
        return "infogail-train " + " ".join(self.overrides)

    @property
    def metrics(self) -> dict[str, Any] | None:
        return read_json(self.run_dir / "metrics.json")

    def complete(self) -> bool:
        """Its ``metrics.json`` exists and reports every iteration (and, staged, every stage)."""
        metrics = self.metrics
        if metrics is None or int(metrics.get("iterations", -1)) < self.iterations:
            return False
        return len(self.stages) <= 1 or metrics.get("progress_stages") == self.stages

    def status(self) -> str:
        """``done``, ``continue from checkpoint.pt`` or ``train``."""
        if self.complete():
            return "done"
        resumable = (self.run_dir / "checkpoint.pt").is_file()
        return "continue from checkpoint.pt" if resumable else "train"

    def check_config(self) -> None:
        """Refuse a run folder whose ``config.yaml`` differs from this run's config (fields
        that a resume may change aside, :data:`~infogail_trl.cli.train.RESUME_MUTABLE`)."""
        path = self.run_dir / "config.yaml"
        if not path.is_file():
            return
        old = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
        new = OmegaConf.to_container(self.config, resolve=True)
        diff = config_differences(old, new, ignore=RESUME_MUTABLE)
        if diff:
            listed = "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in diff.items())
            raise ReproduceError(
                f"{path}: {self.name} was trained with another config ({listed}); retrain it "
                "with --force or write to another --out"
            )


def plan_runs(
    *,
    profile: str,
    tasks: Sequence[str],
    seeds: Sequence[int],
    out: str | os.PathLike,
    data_root: str | os.PathLike,
    overrides: Sequence[str] = (),
    points: int = DEFAULT_PROGRESS_POINTS,
    algos: Sequence[str] | None = None,
) -> list[PlannedRun]:
    """Every run of the reproduction, task by task, seed by seed, row by row of its
    :data:`TASK_PLANS` entry (only those among ``algos``, if given).

    Example:
        >>> runs = plan_runs(profile="quick", tasks=["pass"], seeds=[0], out="out", data_root=".")
        >>> [(r.algo, r.stages) for r in runs], runs[1].run_dir.as_posix()
        ([('infogail', [0, 1, 2]), ('gail', [2]), ('bc', [0])], 'out/runs/pass_gail/seed0')
    """
    runs = []
    for task in tasks:
        for seed in seeds:
            plan = TASK_PLANS[task]
            for algo in (a for a in plan.rows if algos is None or a in algos):
                extra = _overrides(task, algo, profile=profile, seed=seed, data_root=data_root)
                cfg = compose_run_config(
                    task, algo, profile=profile, seed=seed, data_root=data_root, overrides=overrides
                )
                run = PlannedRun(
                    task=task,
                    algo=algo,
                    seed=int(seed),
                    run_dir=Path(out) / "runs" / f"{task}_{algo}" / f"seed{int(seed)}",
                    config=cfg,
                    overrides=[*extra, *overrides],
                )
                iterations = run.iterations
                run.stages = (
                    progress_points(iterations, points=points)
                    if algo in plan.staged
                    else [iterations]
                )
                runs.append(run)
    return runs


def stage_config(run: PlannedRun, iterations: int, resume: Path | None) -> DictConfig:
    cfg = run.config.copy()
    if run.adversarial:
        cfg.trainer.iterations = int(iterations)
    cfg.resume = str(resume) if resume is not None else None
    return cfg

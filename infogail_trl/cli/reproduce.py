"""``infogail-reproduce``: the visual results (pass, turn, traffic) made by one command.

    infogail-reproduce --profile cpu                    # docs/results/cpu/results.md
    infogail-reproduce --profile quick --tasks pass --seeds 0 --out /tmp/quick
    infogail-reproduce --profile cpu --dry-run          # what would be trained, what is done
    infogail-reproduce --profile cpu --seeds 1 --algos gail bc --train-only  # these runs only
    infogail-reproduce --profile cpu --train-only &  # twice: two processes share the runs
    infogail-reproduce --profile cpu --results-only     # results.md of the runs done so far
    infogail-reproduce --profile faithful device=cuda   # hydra overrides for every run

For each task, algorithm (InfoGAIL, GAIL, BC) and seed, a run folder
``OUT/runs/<task>_<algo>/seed<N>`` is written by :func:`~infogail_trl.cli.train.run_training`
with the config ``experiment=<task>[_<algo>] profile=<profile> seed=<N>`` (what
``infogail-train`` composes; the demonstrations are recorded under ``--data-root`` on first
use); ``OUT`` is ``--out``, by default ``docs/results/<profile>``. A run whose
``metrics.json`` is complete is skipped (``--force`` retrains it), one with a ``checkpoint.pt``
and no complete metrics continues from it, and an existing run trained with another config is
an error naming the fields: the command is resumable across sessions. The process training a
run holds its folder's ``training.lock``: two identical commands share the runs out (with
``--train-only`` each passes over what the other holds; without, the runs held elsewhere are
waited for before the results are written).

InfoGAIL runs train in stages (``--progress-points``): BC initialisation, evenly spaced
iterations, the end, each stage a resume of the previous checkpoint, evaluated after it
(``progress/iter_<k>.pt``, ``.json`` in the run folder): the training-progress figure (the
paper's Figures 3-4) and table. Then ``OUT/results.md`` holds, per task, Table 1
(:func:`~infogail_trl.evaluation.mode_classifier_table` on the task's held-out split; the
baselines are cached in ``OUT/table1/``), the behaviour of the codes (InfoGAIL vs GAIL vs BC,
mean ± sd over seeds), the per-run metrics, the targets of issue 9, the figures (copied under
``OUT/figures/``) and the wall times, each with the command that made it.

Traffic is the paper's Table 2 instead (:data:`TABLE2_ROWS`: InfoGAIL with every technique,
its three ablations, GAIL, BC; no latent code): one run per row and seed, each evaluated at its
end on held-out scenarios (``eval.seed_offset``), the distance driven before a crash per row
(mean ± sd over seeds, pooled median and std), the scripted expert on the same scenarios
(cached in ``OUT/table2/``), the paper's ordering checked, and the distance per iteration of
every row (the training batches' ``rollout/mean_distance``) in one figure.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import shlex
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from filelock import FileLock, Timeout
from omegaconf import DictConfig, OmegaConf

from infogail_trl._atomic import atomic_write_text
from infogail_trl._threads import torch_threads
from infogail_trl.cli.train import CONFIG_DIR, RESUME_MUTABLE, config_differences, run_training
from infogail_trl.data.digest import demo_content_sha256

__all__ = [
    "ALGOS",
    "BEHAVIOUR_COLUMNS",
    "PROFILES",
    "TABLE1_OPTIONS",
    "TABLE2_ROWS",
    "TASKS",
    "TASK_PLANS",
    "TaskPlan",
    "PlannedRun",
    "ReproduceError",
    "RunHeldElsewhere",
    "behaviour_markdown",
    "compose_run_config",
    "ensure_run",
    "experiment_name",
    "main",
    "mean_sd",
    "plan_runs",
    "progress_points",
    "reproduce",
    "table1",
    "train_runs",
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
#: Keywords of Table 1's fits per profile (``mode_classifier_table``'s ``options``): the quick
#: profile's (tests, a few hundred pairs) fit smaller versions of every method; the others use
#: the methods' defaults.
TABLE1_OPTIONS: dict[str, dict[str, dict[str, Any]]] = {
    "quick": {
        "kmeans": {"n_init": 1},
        "pca": {"n_init": 1},
        "svm": {"components": 20},
        "cnn": {"epochs": 3},
    },
}
_TABLE1_ORDER = ("chance", "kmeans", "pca", "infogail", "svm", "cnn")
_LABELS = {
    "infogail": "InfoGAIL",
    "gail": "GAIL",
    "bc": "BC",
    "no_wgan": "InfoGAIL\\WGAN",
    "no_ra": "InfoGAIL\\RA",
    "no_rb": "InfoGAIL\\RB",
}
_MANIFEST = "reproduce.json"
#: Held (``flock``) by the process training a run, in its folder; the OS drops it when that
#: process ends, however it ends.
_LOCK = "training.lock"
#: Seconds between looks at runs that another process is training (without ``--train-only``).
_WAIT_S = 30.0


class ReproduceError(RuntimeError):
    """An output folder or run folder that this command must not reuse as it is."""


class RunHeldElsewhere(ReproduceError):
    """Another process is training this run (it holds the run folder's lock)."""


_START = [time.perf_counter()]


def _log(message: str) -> None:
    elapsed = time.perf_counter() - _START[0]
    print(f"[infogail-reproduce {elapsed:.0f} s] {message}", file=sys.stderr, flush=True)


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
    from hydra import compose, initialize_config_dir

    if profile not in PROFILES:
        raise ValueError(f"compose_run_config: unknown profile {profile!r}; known: {PROFILES}")
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(
            "config",
            overrides=[
                *_overrides(task, algo, profile=profile, seed=seed, data_root=data_root),
                *overrides,
            ],
        )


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
def _read_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _write_json(path: Path, value: Any) -> None:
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
        return _read_json(self.run_dir / "metrics.json")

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
    points: int = 4,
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


def _stage_config(run: PlannedRun, iterations: int, resume: Path | None) -> DictConfig:
    cfg = run.config.copy()
    if run.adversarial:
        cfg.trainer.iterations = int(iterations)
    cfg.resume = str(resume) if resume is not None else None
    return cfg


def ensure_run(run: PlannedRun, *, force: bool = False) -> bool:
    """Train ``run`` unless it is complete; returns whether anything was trained.

    The training holds the run folder's lock (``training.lock``, an OS file lock: released
    when the process ends, however it ends); a run another process holds raises
    :class:`RunHeldElsewhere`, so processes that plan the same runs share them out instead of
    training one twice. ``force`` deletes the folder's contents first. A folder with a
    checkpoint and no complete metrics continues from the checkpoint. Each stage
    (:attr:`PlannedRun.stages`) is a :func:`~infogail_trl.cli.train.run_training` to that many
    iterations, resuming the previous stage's checkpoint; a staged run's evaluation after each
    stage is kept as ``progress/iter_<k>.pt`` (trajectories) and ``.json`` (metrics), and its
    ``metrics.json`` reports the stages' summed ``train_wall_time_s``. ``reproduce.json`` in
    the folder records the wall time of what this call ran (training and evaluations).
    """
    if not force:
        run.check_config()
        if run.complete():
            return False
    run.run_dir.mkdir(parents=True, exist_ok=True)
    lock = FileLock(run.run_dir / _LOCK, timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise RunHeldElsewhere(
            f"{run.name}: another process is training it (it holds {lock.lock_file})"
        ) from None
    try:
        if force:
            _clear_run_dir(run.run_dir)
        run.check_config()  # again: the holder before us may have written it
        return not run.complete() and _train_stages(run)
    finally:
        lock.release()


def train_runs(runs: Sequence[PlannedRun], *, force: bool = False, wait: bool = True) -> set[str]:
    """:func:`ensure_run` every run in turn; returns the names of those it trained.

    A run that another process is training is passed over; with ``wait`` it is waited for
    once the others are done (and trained here if that process ended without finishing it),
    so ``runs`` are all complete on return. ``force`` retrains what this call reaches first,
    not what it waited for.

    Example:
        >>> train_runs([])
        set()
    """
    trained: set[str] = set()
    pending, told = list(runs), set()
    while pending:
        held = []
        for run in pending:
            try:
                if ensure_run(run, force=force):
                    trained.add(run.name)
                else:
                    _log(f"{run.name}: complete, skipped ({run.run_dir / 'metrics.json'})")
            except RunHeldElsewhere as err:
                if run.name not in told:
                    _log(f"{err}: {'waiting for it' if wait else 'left to it'}")
                    told.add(run.name)
                held.append(run)
        if not wait or not held:
            break
        time.sleep(_WAIT_S)
        pending, force = held, False
    return trained


def _clear_run_dir(run_dir: Path) -> None:
    """Delete what a run folder holds but its lock (``--force``)."""
    for child in run_dir.iterdir():
        if child.name == _LOCK:
            continue
        shutil.rmtree(child) if child.is_dir() else child.unlink()


def _train_stages(run: PlannedRun) -> bool:
    """Train ``run``'s missing stages (its folder's lock held); returns ``True``."""
    progress = run.run_dir / "progress"
    staged = len(run.stages) > 1
    timing = _read_json(run.run_dir / _MANIFEST) or {"wall_s": 0.0}
    trained = False
    for k, stage in enumerate(run.stages):
        if staged and (progress / f"iter_{stage}.json").is_file():
            continue
        checkpoint = run.run_dir / "checkpoint.pt"
        resume = checkpoint if checkpoint.is_file() else None
        if resume is not None and run.adversarial:
            done = int(
                torch.load(resume, map_location="cpu", weights_only=False, mmap=True)["iteration"]
            )
            if done > stage:
                raise ReproduceError(
                    f"{resume}: {run.name} is at iteration {done}, past the evaluation point "
                    f"{stage} of {run.stages} (other --progress-points than it was trained "
                    "with?); retrain it with --force"
                )
        _log(
            f"{run.name}: training to iteration {stage} (stage {k + 1}/{len(run.stages)})"
            + (f", continuing {checkpoint}" if resume else "")
        )
        t0, trained = time.perf_counter(), True
        with torch_threads(int(run.config.get("threads", 1))):
            metrics = run_training(_stage_config(run, stage, resume), run.run_dir)
        timing["wall_s"] = round(float(timing["wall_s"]) + time.perf_counter() - t0, 2)
        _write_json(run.run_dir / _MANIFEST, timing)
        if staged:
            progress.mkdir(exist_ok=True)
            shutil.copyfile(run.run_dir / "eval_trajectories.pt", progress / f"iter_{stage}.pt")
            _write_json(progress / f"iter_{stage}.json", metrics)
    if staged:
        _sum_stage_times(run)
    return trained


def _sum_stage_times(run: PlannedRun) -> None:
    """The final ``metrics.json`` (and ``report.md``) of a staged run: summed stage times."""
    from infogail_trl import evaluation

    stages = [_read_json(run.run_dir / "progress" / f"iter_{k}.json") for k in run.stages]
    metrics = dict(run.metrics or {})
    metrics["train_wall_time_stages_s"] = [float(s["train_wall_time_s"]) for s in stages]
    metrics["train_wall_time_s"] = round(sum(metrics["train_wall_time_stages_s"]), 2)
    metrics["progress_stages"] = list(run.stages)
    evaluation.write_report(
        run.run_dir,
        metrics=metrics,
        config_yaml=(run.run_dir / "config.yaml").read_text(),
        figures=sorted((run.run_dir / "figures").glob("*.png")),
        title=str(run.config.name),
    )


# ------------------------------------------------------------------------------ tables
def mean_sd(values: Sequence[float | None], *, digits: int = 3) -> str:
    """``"mean ± sd"`` (sample sd) of the numbers among ``values``; one: the number; none:
    ``"n/a"``.

    Example:
        >>> mean_sd([0.9, 0.8]), mean_sd([2, None]), mean_sd([None], digits=1)
        ('0.850 ± 0.071', '2.000', 'n/a')
    """
    present = [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
    if not present:
        return "n/a"
    text = f"{np.mean(present):.{digits}f}"
    if len(present) > 1:
        text += f" ± {np.std(present, ddof=1):.{digits}f}"
    return text


def _file_key(path: Path) -> dict[str, Any]:
    """What identifies a file's version: its name, size and SHA-256 (not its path or
    modification time, so a fresh checkout or a copy of the output folder keeps its caches)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            digest.update(chunk)
    return {"name": path.name, "bytes": path.stat().st_size, "sha256": digest.hexdigest()}


def table1(
    runs: Sequence[PlannedRun],
    *,
    cache_dir: Path,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    force: bool = False,
) -> list[dict[str, Any]]:
    """Table 1 of one task, one :func:`~infogail_trl.evaluation.mode_classifier_table` per
    InfoGAIL run of ``runs``: its seed's column.

    All columns use the task's held-out split of the training (``env.demos.heldout_share``,
    ``split_seed``: the same for every run seed); the baselines (K-means, PCA, SVM, CNN) are
    fitted on its train split with the run's seed, the InfoGAIL row is the run's posterior Q.
    Both are cached in ``cache_dir/<task>_seed<s>.json``, reused while the demonstration file
    (by content), split, seed and ``options`` (and, for Q, the checkpoint) are the same, unless
    ``force``. A run folder without its ``checkpoint.pt`` (a checkout: checkpoints are not
    committed) reuses its cached Q row if the rest of the key matches.
    """
    from infogail_trl.evaluation import METHODS, mode_classifier_table
    from infogail_trl.experiment import build_task, load_expert_demos, load_run

    infogail = [r for r in runs if r.algo == "infogail"]
    if not infogail:
        return []
    cfg = infogail[0].config
    task = build_task(cfg)
    demo_path = task.demo_path(data_root=cfg.get("data_root"))
    split: list[Any] = []

    def demos() -> tuple[Any, Any]:
        if not split:
            split.extend(task.split_demos(load_expert_demos(cfg, task=task)))
        return split[0], split[1]

    tables = []
    # the demonstrations by content (a metadata-only change of the recorder keeps the caches),
    # hashed once per task, not once per seed
    demo_key = {"name": demo_path.name, "messages_sha256": demo_content_sha256(demo_path)}
    for run in infogail:
        key = {
            "demos": demo_key,
            "heldout_share": task.heldout_share,
            "split_seed": int(cfg.env.demos.get("split_seed", 0)),
            "methods": list(METHODS),
            "options": json.loads(json.dumps(dict(options or {}))),
            "seed": run.seed,
        }
        checkpoint = run.run_dir / "checkpoint.pt"
        path = cache_dir / f"{run.task}_seed{run.seed}.json"
        cached = {} if force else (_read_json(path) or {})
        changed = False
        if cached.get("key") != key:
            changed = True
            _log(f"{run.task}: Table 1 baselines, seed {run.seed}")
            train, heldout = demos()
            cached = {
                "key": key,
                "table": mode_classifier_table(
                    train, heldout=heldout, methods=METHODS, seed=run.seed, options=options
                ),
            }
        q_cached = cached.get("infogail") or {}
        if not checkpoint.is_file():
            same = {k: v for k, v in q_cached.get("key", {}).items() if k != "checkpoint"} == key
            if not same:
                raise ReproduceError(
                    f"{checkpoint} is absent and {path} holds no InfoGAIL Q row for this run "
                    "(demos, split, seed, options): Table 1's Q row needs the checkpoint; "
                    "retrain the run (--force)"
                )
            _log(f"{run.task} seed {run.seed}: no checkpoint.pt, the Q row of Table 1 is cached")
        q_key = {**key, "checkpoint": _file_key(checkpoint)} if checkpoint.is_file() else None
        if q_key is not None and q_cached.get("key") != q_key:
            changed = True
            train, heldout = demos()
            q = mode_classifier_table(
                train,
                heldout=heldout,
                posterior=load_run(run.run_dir).posterior,
                methods=(),
                seed=run.seed,
            )
            cached["infogail"] = {"key": q_key, "row": q["rows"]["infogail"]}
        if changed:
            _write_json(path, cached)
        baselines = cached["table"]
        rows = {**baselines["rows"], "infogail": cached["infogail"]["row"]}
        tables.append({**baselines, "rows": {n: rows[n] for n in _TABLE1_ORDER if n in rows}})
    return tables


#: Columns of the behaviour table: (metrics.json key, header).
BEHAVIOUR_COLUMNS = (
    ("posterior_accuracy", "posterior accuracy (Q, held-out)"),
    ("modes_reproduced", "modes reproduced"),
    ("code_consistency", "code consistency"),
    ("crash_rate", "crash / off-road rate"),
    ("mean_distance", "mean distance [m]"),
    ("train_wall_time_s", "train wall time [s]"),
)


def behaviour_markdown(metrics: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """One row per algorithm (``{algo: [metrics.json of each seed]}``), mean ± sd over seeds.

    Example:
        >>> m = {"bc": [{"modes_reproduced": 0, "crash_rate": 0.5},
        ...             {"modes_reproduced": 1, "crash_rate": 0.25}]}
        >>> print(behaviour_markdown(m).splitlines()[2])
        | BC | 2 | n/a | 0.50 ± 0.71 | n/a | 0.375 ± 0.177 | n/a | n/a |
    """
    header = ["method", "seeds", *(h for _, h in BEHAVIOUR_COLUMNS)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    digits = {"modes_reproduced": 2, "mean_distance": 1, "train_wall_time_s": 0}
    for algo, runs in metrics.items():
        cells = [_LABELS.get(algo, algo), str(len(runs))]
        cells += [
            mean_sd([m.get(key) for m in runs], digits=digits.get(key, 3))
            for key, _ in BEHAVIOUR_COLUMNS
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _per_code_markdown(runs: Sequence[PlannedRun]) -> str:
    """Per run and code: the mode it was matched to, its share, and its rollouts by mode."""
    lines = []
    for run in runs:
        m = run.metrics or {}
        names = list(m.get("mode_names") or [])
        if not lines:
            header = ["run", "code", "matched mode", "share", *names, "none (crash, no mode)"]
            lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        counts = m.get("code_counts") or []
        per_code = int(m.get("episodes_per_code", 0))
        for code, row in enumerate(counts):
            mode = (m.get("code_to_mode") or [])[code]
            share = (m.get("code_share") or [])[code]
            cells = [
                f"{_LABELS[run.algo]} seed {run.seed}",
                str(code),
                names[mode] if 0 <= mode < len(names) else "-",
                "n/a" if share is None else f"{share:.2f}",
                *(str(c) for c in row),
                str(per_code - sum(row)),
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _progress_markdown(run: PlannedRun) -> str:
    header = ["iteration", "posterior accuracy", "modes reproduced", "code consistency"]
    header += ["crash / off-road rate", "mean distance [m]", "stage train time [s]"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for k in run.stages:
        m = _read_json(run.run_dir / "progress" / f"iter_{k}.json") or {}
        cells = [("0 (BC init)" if k == 0 else str(k))]
        for key, digits in (
            ("posterior_accuracy", 3),
            ("modes_reproduced", 0),
            ("code_consistency", 2),
            ("crash_rate", 2),
            ("mean_distance", 1),
            ("train_wall_time_s", 0),
        ):
            cells.append(mean_sd([m.get(key)], digits=digits))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ figures
def _interpolated_figure(run: PlannedRun, out: Path, *, force: bool) -> Path | None:
    """Rollouts of the one-hot codes and of the midpoint of codes 0 and 1 (``[0.5, 0.5]``)."""
    from infogail_trl.evaluation import interpolated_code_figure, rollout_codes
    from infogail_trl.experiment import build_task, load_run

    if str(run.config.latent.get("prior", "categorical")) != "categorical":
        return None
    dim = int(run.config.latent.dim)
    if dim < 2:
        return None
    codes = torch.cat([torch.eye(dim), (torch.eye(dim)[:1] + torch.eye(dim)[1:2]) / 2])
    cache = run.run_dir / "interpolated_trajectories.pt"
    if not (cache.is_file() or (run.run_dir / "checkpoint.pt").is_file()):
        return out if out.is_file() else None  # a checkout: the committed figure, if any
    if not _stale(cache, [run.run_dir / "checkpoint.pt"], force=force):
        if not _stale(out, [cache]):
            return out
        trajectories = torch.load(cache, weights_only=False)
    else:
        loaded = load_run(run.run_dir)
        rollout = rollout_codes(
            loaded.policy,
            loaded.env_factory_for(loaded.latent),
            loaded.latent,
            codes=codes,
            episodes_per_code=int(run.config.eval.episodes_per_code),
            steps=loaded.task.horizon,
            seed=run.seed,
            deterministic=bool(run.config.eval.get("deterministic", False)),
        )
        trajectories = {k: v for k, v in loaded.task.trajectories(rollout).items() if k != "frames"}
        torch.save(trajectories, cache)
    return interpolated_code_figure(
        trajectories,
        codes=codes,
        out=out,
        title=f"InfoGAIL seed {run.seed}: codes one-hot and [0.5, 0.5]",
        **build_task(run.config).figure_options(),
    )


def _progress_figure(run: PlannedRun, out: Path, *, force: bool) -> Path | None:
    from infogail_trl.evaluation import training_progress_figure
    from infogail_trl.experiment import build_task

    if len(run.stages) < 2:
        return None
    sources = [run.run_dir / "progress" / f"iter_{k}.pt" for k in run.stages]
    if not all(source.is_file() for source in sources):
        return out if out.is_file() else None  # a checkout: the committed figure, if any
    if not _stale(out, sources, force=force):
        return out
    stages = [
        (
            "BC init" if k == 0 else f"iteration {k}",
            torch.load(run.run_dir / "progress" / f"iter_{k}.pt", weights_only=False),
        )
        for k in run.stages
    ]
    options = build_task(run.config).figure_options()
    options["panel_size"] = (5.0, options["panel_size"][1])
    return training_progress_figure(stages, out=out, **options)


def _stale(target: Path, sources: Sequence[Path], *, force: bool = False) -> bool:
    """Whether ``target`` must be (re)drawn: absent, older than one of ``sources``, or
    ``force``. Absent sources do not count: a checkout has the committed figures but not the
    ``.pt`` files they were drawn from."""
    if force or not target.is_file():
        return True
    made = target.stat().st_mtime_ns
    return any(source.is_file() and source.stat().st_mtime_ns > made for source in sources)


def _link(path: Path, root: Path) -> str:
    return path.resolve().relative_to(root.resolve()).as_posix()


# ------------------------------------------------------------------------------ results.md
def _trunk_text(cfg: DictConfig) -> str:
    from infogail_trl.experiment import build_task

    trunk = build_task(cfg).features_transform()
    if trunk is None:
        return "none (the policy reads the frame `pixels`)"
    resize = (
        "" if trunk.resize is None else f", frames resized to {trunk.resize[0]}x{trunk.resize[1]}"
    )
    return f"{trunk.arch} cut at {trunk.layer}{resize}, weights **{trunk.weights_source}**"


def _settings_rows(cfg: DictConfig) -> list[tuple[str, str]]:
    """(setting, value) of one run's config, as the page's settings table lists them."""
    return [
        ("trunk (env.features)", _trunk_text(cfg)),
        ("frame (env.frame)", f"{cfg.env.frame.height}x{cfg.env.frame.width}"),
        ("demonstrations per mode", str(cfg.env.demos.episodes_per_mode)),
        (
            "held-out split",
            f"heldout_share {OmegaConf.select(cfg, 'env.demos.heldout_share', default=0.0)}, "
            f"split_seed {OmegaConf.select(cfg, 'env.demos.split_seed', default=0)}",
        ),
        ("iterations (InfoGAIL, GAIL)", str(cfg.trainer.iterations)),
        ("envs per iteration", str(cfg.env.n_envs)),
        ("BC epochs", str(cfg.trainer.bc_epochs)),
        ("evaluation rollouts per code", str(cfg.eval.episodes_per_code)),
        ("device / threads", f"{cfg.get('device', 'auto')} / {cfg.get('threads', 1)}"),
    ]


def _settings_markdown(configs: Mapping[str, DictConfig]) -> str:
    """The settings table of the page: one column per task (``configs``: task -> a run's config)."""
    columns = [_settings_rows(cfg) for cfg in configs.values()]
    lines = ["| setting | " + " | ".join(configs) + " |", "|---|" + "---|" * len(configs)]
    for i, (label, _) in enumerate(columns[0]):
        lines.append(f"| {label} | " + " | ".join(column[i][1] for column in columns) + " |")
    return "\n".join(lines)


def _targets_markdown(tables: Sequence[Mapping[str, Any]], by_algo: Mapping[str, list]) -> str:
    """Issue 9's targets, checked on the measured numbers."""

    def mean(name: str) -> float | None:
        values = [t["rows"][name]["accuracy"] for t in tables if name in t["rows"]]
        return float(np.mean(values)) if values else None

    q, cnn = mean("infogail"), mean("cnn")
    unsup = [v for v in (mean("kmeans"), mean("pca")) if v is not None]
    info, bc = by_algo.get("infogail", []), by_algo.get("bc", [])
    lines = ["| target | measured | met |", "|---|---|---|"]

    def row(text: str, measured: str, ok: bool) -> None:
        lines.append(f"| {text} | {measured} | {'yes' if ok else 'no'} |")

    if q is not None and unsup:
        row(
            "Q above every unsupervised baseline (Table 1 means)",
            f"{q:.3f} vs {max(unsup):.3f}",
            q > max(unsup),
        )
    if q is not None and cnn:
        row("Q >= 0.95 x CNN (Table 1 means)", f"{q / cnn:.3f} x CNN", q / cnn >= 0.95)
    if info:
        modes = [m.get("modes_reproduced") for m in info]
        wanted = int(info[0].get("num_modes", 2))
        row(
            f"InfoGAIL reproduces all {wanted} modes (each seed)",
            ", ".join(str(v) for v in modes),
            all(v == wanted for v in modes),
        )
        consistency = [float(m.get("code_consistency", 0.0)) for m in info]
        row(
            "code consistency >= 0.9 (each seed)",
            ", ".join(f"{v:.2f}" for v in consistency),
            min(consistency) >= 0.9,
        )
    if info and bc:
        crash_info = float(np.mean([m.get("crash_rate", 1.0) for m in info]))
        crash_bc = float(np.mean([m.get("crash_rate", 1.0) for m in bc]))
        row(
            "InfoGAIL crash rate <= BC's (means)",
            f"{crash_info:.2f} vs {crash_bc:.2f}",
            crash_info <= crash_bc,
        )
    return "\n".join(lines)


def _task_section(
    task: str,
    runs: Sequence[PlannedRun],
    *,
    out: Path,
    command: str,
    options: Mapping[str, Any],
    force: bool,
) -> list[str]:
    figures = out / "figures" / task
    figures.mkdir(parents=True, exist_ok=True)
    seeds = sorted({r.seed for r in runs})
    by_algo = {a: [r.metrics or {} for r in runs if r.algo == a] for a in TASK_PLANS[task].rows}
    tables = table1(runs, cache_dir=out / "table1", options=options, force=force)
    _log(f"{task}: Table 1 done; figures")
    first = runs[0].config
    lines = [f"## {task}", ""]

    lines += [f"### Table 1 ({task}): the mode of single (frame, aux, action) pairs", ""]
    lines += [f"`{command}`", ""]
    if not tables:
        lines += ["No complete InfoGAIL run of this task yet: Table 1 is not written.", ""]
    else:
        lines += _table1_lines(task, tables, first, options)
    lines += _behaviour_lines(task, runs, by_algo, first, command, out, tables)
    lines += _figure_lines(task, runs, seeds, figures, out, force=force)
    return lines


def _table1_lines(
    task: str, tables: Sequence[Mapping[str, Any]], first: DictConfig, options: Mapping[str, Any]
) -> list[str]:
    from infogail_trl.evaluation import mode_classifier_markdown

    lines = [mode_classifier_markdown(tables, paper=task == "pass"), ""]
    t0 = tables[0]
    lines += [
        f"Accuracy on the held-out demonstrations ({t0['episodes']['heldout']} episodes, "
        f"{t0['steps']['heldout']} pairs; train split {t0['episodes']['train']} episodes, "
        f"{t0['steps']['train']} pairs): the split the training uses (env.demos.heldout_share "
        f"{first.env.demos.heldout_share}, split_seed {first.env.demos.split_seed}), the same for "
        "every seed. Column `seed s`: the baselines fitted with seed s (their random "
        "initialisations and the CNN's batch order) and the posterior Q of InfoGAIL run seed "
        "s. Every method is fitted and matched (codes to modes) on the train split and scored "
        "on the held-out one (`mode_classifier_table`). Inputs: "
        f"`{t0['inputs']['frame']}` + {', '.join(t0['inputs']['vectors'])}.",
        "",
    ]
    if options:
        lines += [
            f"Fits at this profile's budget (TABLE1_OPTIONS): `{json.dumps(dict(options))}`.",
            "",
        ]
    return lines


def _behaviour_lines(
    task: str,
    runs: Sequence[PlannedRun],
    by_algo: Mapping[str, list],
    first: DictConfig,
    command: str,
    out: Path,
    tables: Sequence[Mapping[str, Any]],
) -> list[str]:
    from infogail_trl.cli.evaluate import metrics_table

    named = next((m for ms in by_algo.values() for m in ms if m.get("mode_names")), {})
    mode_names = named.get("mode_names", [])
    lines: list[str] = []
    lines += [f"### Behaviour of the codes ({task}; modes: {', '.join(mode_names)})", ""]
    lines += [f"`{command}`", "", behaviour_markdown(by_algo), ""]
    lines += [
        f"Per code, {first.eval.episodes_per_code} rollouts of {first.env.horizon} steps with the "
        "code held fixed and actions sampled; a rollout follows a mode or none (crashed, off "
        "road, or neither). Posterior accuracy here is that of metrics.json (codes matched on the "
        "held-out pairs themselves); Table 1 matches on the train split. GAIL's Q is a probe "
        "(not in its reward); BC has none. Mean ± sample sd over the seeds.",
        "",
    ]
    run_dirs = [r.run_dir for r in runs]
    lines += ["### Per run", ""]
    lines += [
        "`infogail-eval --table " + " ".join(_link(d, out) for d in run_dirs) + f"` (in {out})",
        "",
        metrics_table(run_dirs),
        "",
        _per_code_markdown(runs),
        "",
    ]
    lines += [f"### Targets (issue 9, {task})", "", _targets_markdown(tables, by_algo), ""]
    return lines


def _figure_lines(
    task: str,
    runs: Sequence[PlannedRun],
    seeds: Sequence[int],
    figures: Path,
    out: Path,
    *,
    force: bool,
) -> list[str]:
    from infogail_trl.cli.evaluate import compare_runs

    lines = [f"### Figures ({task})", ""]
    for seed in seeds:
        trio = {r.algo: r for r in runs if r.seed == seed}
        if set(trio) != set(ALGOS):
            continue  # a seed whose three runs are not all complete: no comparison yet
        path = figures / f"compare_seed{seed}.png"
        dirs = [trio[a].run_dir for a in ("bc", "gail", "infogail")]
        sources = [d / "eval_trajectories.pt" for d in dirs]
        if not all(source.is_file() for source in sources) and not path.is_file():
            continue  # a checkout without the rollouts, and no committed figure
        if _stale(path, sources, force=force):
            compare_runs(dirs, path)
        compare = "infogail-eval --compare " + " ".join(
            _link(trio[a].run_dir, out) for a in ("bc", "gail", "infogail")
        )
        lines += [
            f"**Expert (held-out demonstrations, by mode) vs BC, GAIL, InfoGAIL, seed {seed}** "
            f"(`{compare} --out {_link(path, out)}`):",
            "",
            f"![{task} compare seed {seed}]({_link(path, out)})",
            "",
        ]
    lines += [
        "**Trajectories by code and frame strips, every run** (the run's `figures/`, drawn by "
        "its evaluation):",
        "",
        "| run | " + " | ".join(f"seed {s}" for s in seeds) + " |",
        "|" + "---|" * (len(seeds) + 1),
    ]
    for algo in ALGOS:
        cells = []
        for seed in seeds:
            run = next((r for r in runs if r.algo == algo and r.seed == seed), None)
            if run is None:
                cells.append("not trained yet")
                continue
            links = []
            for name in ("trajectories", "frames"):
                src = run.run_dir / "figures" / f"{name}.png"
                if src.is_file():
                    dst = figures / f"{algo}_seed{run.seed}_{name}.png"
                    shutil.copyfile(src, dst)
                    links.append(f"[{name}]({_link(dst, out)})")
            cells.append(", ".join(links) or "-")
        lines.append(f"| {_LABELS[algo]} | " + " | ".join(cells) + " |")
    lines.append("")
    for run in (r for r in runs if r.algo == "infogail"):
        frames = figures / f"infogail_seed{run.seed}_frames.png"
        if frames.is_file():
            lines += [
                f"**InfoGAIL seed {run.seed}: frames per code** (6 frames of the first rollout of "
                "each code, left to right in time):",
                "",
                f"![{task} frames seed {run.seed}]({_link(frames, out)})",
                "",
            ]
        path = _interpolated_figure(
            run, figures / f"infogail_seed{run.seed}_interpolated.png", force=force
        )
        if path is not None:
            lines += [
                f"**InfoGAIL seed {run.seed}: the codes one-hot and interpolated [0.5, 0.5]** "
                f"({run.config.eval.episodes_per_code} sampled rollouts per code):",
                "",
                f"![{task} interpolated seed {run.seed}]({_link(path, out)})",
                "",
            ]
        path = _progress_figure(run, figures / f"infogail_seed{run.seed}_progress.png", force=force)
        if path is None:
            lines += [
                f"Training progress of InfoGAIL seed {run.seed}: not drawn, the run was "
                "evaluated at its end only (--progress-points 1).",
                "",
            ]
        else:
            lines += [
                f"**InfoGAIL seed {run.seed}: training progress** (evaluated after iterations "
                f"{', '.join(str(k) for k in run.stages)}; each stage resumes the previous "
                "checkpoint):",
                "",
                f"![{task} progress seed {run.seed}]({_link(path, out)})",
                "",
                _progress_markdown(run),
                "",
            ]
    return lines


# ------------------------------------------------------------------------------ Table 2
def expert_row(
    runs: Sequence[PlannedRun], *, cache_dir: Path, force: bool = False
) -> list[dict[str, Any]]:
    """Table 2's expert row: per seed of ``runs``, the scripted expert
    (:func:`~infogail_trl.experts.driving.expert_rollouts`) on the held-out scenarios the runs
    of that seed are evaluated on (``eval.episodes_per_code`` envs seeded from ``seed +
    eval.seed_offset``), as metrics like a run's (``distances``, ``mean_distance``, ...).
    Cached in ``cache_dir/expert_seed<s>.json`` while the scenario, expert and seeds are the
    same, unless ``force``. The frames are not needed: they are rendered at 16x16.
    """
    from infogail_trl.evaluation import distance_metrics
    from infogail_trl.experiment import build_task
    from infogail_trl.experts.driving import expert_rollouts

    rows = []
    for seed in sorted({r.seed for r in runs}):
        cfg = next(r.config for r in runs if r.seed == seed)
        task = build_task(cfg)
        first = int(cfg.seed) + int(OmegaConf.select(cfg, "eval.seed_offset", default=0))
        env_seeds = [first + i for i in range(int(cfg.eval.episodes_per_code))]
        gym_config = {**task.gym_config(), "observation": {"width": 16, "height": 16}}
        section = OmegaConf.select(cfg, "env.expert", default=None)
        params = {} if section is None else OmegaConf.to_container(section, resolve=True)
        key = {
            "scenario": task.scenario,
            "gym_config": json.loads(json.dumps(gym_config)),
            "expert": params,
            "env_seeds": env_seeds,
            "seed": seed,
        }
        path = cache_dir / f"expert_seed{seed}.json"
        cached = None if force else _read_json(path)
        if cached is None or cached.get("key") != key:
            _log(f"{task.scenario}: the expert on {len(env_seeds)} held-out scenarios, seed {seed}")
            episodes = expert_rollouts(
                task.scenario, env_seeds=env_seeds, seed=seed, env_config=gym_config, params=params
            )
            distances = [round(e.distance, 2) for e in episodes]
            crashed = [e.crashed or e.offroad for e in episodes]
            cached = {
                "key": key,
                "metrics": {
                    **distance_metrics(distances, crashed),
                    "distances": distances,
                    "steps": [e.steps for e in episodes],
                },
            }
            _write_json(path, cached)
        rows.append(cached["metrics"])
    return rows


def _table2_settings(cfg: DictConfig) -> str:
    t = cfg.trainer
    rows = [
        ("envs (trajectories) per iteration", str(cfg.env.n_envs)),
        ("iterations (adversarial rows)", str(t.iterations)),
        ("episode horizon (steps at 10 Hz)", str(cfg.env.horizon)),
        ("demonstrations", f"{cfg.env.demos.episodes_per_mode} x {cfg.env.horizon} steps"),
        (
            "reward (adversarial rows)",
            f"{t.critic_reward_offset} per step alive + {t.critic_reward_scale} x r(D) "
            f"+ lambda0 x speed along the lane / 30 m/s (lambda0 = {t.lambda_env}; \\RA, GAIL: 0)",
        ),
        ("critic (\\WGAN, GAIL: the GAN objective)", f"{t.critic_loss}, lr {t.critic_lr}"),
        ("replay buffer (\\RB, GAIL: none)", f"{t.replay_buffer_size} frames"),
        ("critic steps per iteration", f"{t.critic_steps} (+{t.critic_warmup_steps} early)"),
        ("BC epochs (every row's initialisation)", str(t.bc_epochs)),
        (
            "evaluation",
            f"{cfg.eval.episodes_per_code} episodes per run, env seeds seed + "
            f"{OmegaConf.select(cfg, 'eval.seed_offset', default=0)} + i (held out)",
        ),
        ("trunk (env.features)", _trunk_text(cfg)),
    ]
    return "\n".join(["| setting | value |", "|---|---|", *[f"| {k} | {v} |" for k, v in rows]])


def _table2_section(
    task: str,
    runs: Sequence[PlannedRun],
    *,
    out: Path,
    command: str,
    options: Mapping[str, Any],
    force: bool,
) -> list[str]:
    """Table 2 of ``task`` (traffic): distances per row, the expert, targets, curves."""
    from infogail_trl.evaluation import (
        learning_curves_figure,
        read_scalar_curve,
        table2_markdown,
        table2_rows,
        table2_targets,
    )

    plan = TASK_PLANS[task]
    by_row = {row: [r.metrics or {} for r in runs if r.algo == row] for row in plan.rows}
    expert = expert_row(runs, cache_dir=out / "table2", force=force)
    rows = table2_rows({**by_row, "expert": expert})
    first = runs[0].config
    lines = [f"## {task}: Table 2, distance driven before a crash (no latent code)", ""]
    lines += [f"`{command}`", "", table2_markdown(rows), ""]
    lines += [
        f"Distance: x travelled [m] in the first episode of each evaluation rollout, until a "
        f"crash or leaving the road, within {first.env.horizon} steps at 10 Hz; actions sampled; "
        "held-out scenarios (env seeds never used by training). Mean ± sample sd over seeds "
        "of each run's mean; median and std over every episode of the row. The expert: the "
        "scripted driver that recorded the demonstrations, on the same scenarios "
        "(`expert_rollouts`, cached in table2/). The paper's numbers are TORCS rollouts in "
        "its own (unstated) units: compare orderings, not values.",
        "",
        "Settings (each row is `configs/experiment/traffic[_<row>].yaml`, one change each from "
        "`traffic`):",
        "",
        _table2_settings(first),
        "",
    ]
    lines += ["### Targets (issue 10: the paper's ordering)", ""]
    lines += ["| target | measured | met |", "|---|---|---|"]
    lines += [f"| {t} | {m} | {'yes' if ok else 'no'} |" for t, m, ok in table2_targets(rows)]
    lines += ["", "### Per run", ""]
    lines += [
        "| row | seed | mean distance | median | std | crash rate | train wall time [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        m = run.metrics or {}
        lines.append(
            f"| {_LABELS[run.algo]} | {run.seed} | {m.get('mean_distance', 0.0):.1f} | "
            f"{m.get('median_distance', 0.0):.1f} | {m.get('std_distance', 0.0):.1f} | "
            f"{m.get('crash_rate', 0.0):.2f} | {m.get('train_wall_time_s', 0.0):.0f} |"
        )
    curves = {}
    for row in plan.rows:
        seeds = [r for r in runs if r.algo == row and r.adversarial]
        found = [
            read_scalar_curve(r.run_dir)
            for r in seeds
            if (r.run_dir / "logs" / "scalars" / "rollout" / "mean_distance.csv").is_file()
        ]
        if found:
            curves[row] = found
    levels = {k: rows[k]["mean"] for k in ("bc", "expert") if k in rows}
    lines += [""]
    if curves:
        figure = learning_curves_figure(
            curves,
            levels=levels,
            out=out / "figures" / task / "learning_curves.png",
            title=f"{task}: distance per iteration (training batches, mean over seeds)",
        )
        lines += [
            "### Learning curves",
            "",
            "Distance per iteration: the first episode of each env of the iteration's training "
            "batch (`rollout/mean_distance` in the run's logs; training scenarios, sampled "
            "actions), mean over seeds, the seeds' range shaded; BC and the expert (evaluation "
            "means) as lines.",
            "",
            f"![{task} learning curves]({_link(figure, out)})",
            "",
        ]
    return lines


_SECTIONS = {"table1": _task_section, "table2": _table2_section}


def _wall_markdown(runs: Sequence[PlannedRun], trained: set[str]) -> str:
    lines = [
        "| run | train wall time [s] (metrics.json) | training + evaluations [s] | this call |",
        "|---|---|---|---|",
    ]
    total_train = total_wall = 0.0
    for run in runs:
        m = run.metrics or {}
        t = float(m.get("train_wall_time_s", 0.0))
        timing = _read_json(run.run_dir / _MANIFEST)
        w = float(timing["wall_s"]) if timing else None
        total_train += t
        total_wall += w or 0.0
        lines.append(
            f"| {run.name} | {t:.0f} | {'-' if w is None else f'{w:.0f}'} | "
            f"{'trained' if run.name in trained else 'skipped (complete)'} |"
        )
    lines.append(f"| **total** | **{total_train:.0f}** | **{total_wall:.0f}** | |")
    return "\n".join(lines)


def _command(
    profile: str, tasks: Sequence[str], seeds: Sequence[int], extra: Sequence[str], *, out: Path
) -> str:
    words = ["infogail-reproduce", "--profile", profile, "--tasks", *tasks, "--seeds"]
    words += [str(s) for s in seeds]
    if out != Path("docs") / "results" / profile:
        words += ["--out", shlex.quote(str(out))]
    return " ".join([*words, *extra])


# ------------------------------------------------------------------------------ entry
def reproduce(
    *,
    profile: str,
    tasks: Sequence[str] = TASKS,
    seeds: Sequence[int] = (0, 1, 2),
    out: str | os.PathLike | None = None,
    data_root: str | os.PathLike | None = None,
    force: bool = False,
    dry_run: bool = False,
    overrides: Sequence[str] = (),
    points: int = 4,
    algos: Sequence[str] | None = None,
    train_only: bool = False,
    results_only: bool = False,
) -> Path | None:
    """Train what is missing, then write ``out/results.md``; returns its path (``dry_run``:
    prints the plan, writes nothing, returns ``None``).

    ``train_only`` trains the planned runs (of ``algos`` only, if given) and stops there,
    returning ``None``: to share the training among processes, which pass over the runs
    another one is training (:func:`train_runs`; machines that share no file locks give each
    its own ``--algos`` or ``--seeds``); a later call without it writes ``results.md``, and
    one that finds runs held waits for them.
    ``results_only`` trains nothing: ``results.md`` is written from the planned runs that are
    complete, and lists the others as not trained yet (a reproduction in progress).

    ``out`` defaults to ``docs/results/<profile>`` (so one profile never overwrites another's
    results; a folder holding another profile's results is refused unless ``force``),
    ``data_root`` (where the demonstrations are, recorded on first use) to the current
    directory.
    """
    t_start = _START[0] = time.perf_counter()
    out = Path(out) if out is not None else Path("docs") / "results" / profile
    data_root = Path(data_root) if data_root is not None else Path.cwd()
    unknown = [t for t in tasks if t not in TASKS]
    if unknown or not tasks or not seeds:
        raise ValueError(
            f"infogail-reproduce: tasks must be among {TASKS} and seeds given, got tasks "
            f"{list(tasks)}, seeds {list(seeds)}"
        )
    if algos is not None and (not algos or any(a not in ROWS for a in algos)):
        raise ValueError(f"infogail-reproduce: algos must be among {ROWS}, got {list(algos)}")
    if train_only and results_only:
        raise ValueError("infogail-reproduce: train_only and results_only exclude each other")
    if algos is not None and not train_only:
        left_out = {t: [r for r in TASK_PLANS[t].rows if r not in algos] for t in tasks}
        if any(left_out.values()):
            raise ValueError(
                f"infogail-reproduce: algos {list(algos)} needs train_only (--train-only): the "
                "results compare every row of a task, and these are left out: "
                + "; ".join(f"{t}: {rows}" for t, rows in left_out.items() if rows)
            )
    runs = plan_runs(
        profile=profile,
        tasks=tasks,
        seeds=seeds,
        out=out,
        data_root=data_root,
        overrides=overrides,
        points=points,
        algos=algos,
    )
    manifest = _read_json(out / _MANIFEST)
    if manifest is not None and manifest.get("profile") != profile and not force:
        raise ReproduceError(
            f"{out} holds the results of profile {manifest.get('profile')!r}, not {profile!r}; "
            "write to another --out (or --force to retrain there)"
        )
    if dry_run:
        for run in runs:
            run.check_config()
            stages = f" (evaluated after iterations {run.stages})" if len(run.stages) > 1 else ""
            print(f"{run.name}: {'train' if force else run.status()}{stages} -> {run.run_dir}")
            print(f"    {run.command}")
        print(f"results: {out / 'results.md'}")
        return None
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / _MANIFEST, {"profile": profile})
    missing = [run for run in runs if results_only and not run.complete()]
    absent = {id(run) for run in missing}
    trained = set() if results_only else train_runs(runs, force=force, wait=not train_only)
    runs = [run for run in runs if id(run) not in absent]
    if not runs:
        raise ReproduceError(f"{out}: no complete run to write results from (--results-only)")
    t_runs = time.perf_counter() - t_start
    if train_only:
        _log(f"trained {len(trained)} of {len(runs)} runs ({t_runs:.0f} s); no results written")
        return None

    command = _command(
        profile,
        tasks,
        [int(s) for s in seeds],
        [*overrides, *(["--results-only"] * results_only)],
        out=out,
    )
    options = TABLE1_OPTIONS.get(profile, {})
    cfg = runs[0].config
    first_configs: dict[str, DictConfig] = {}
    for run in runs:
        first_configs.setdefault(run.task, run.config)
    lines = [
        f"# Visual InfoGAIL results: profile `{profile}`",
        "",
        f"Everything below was made by `{command}` (run from the repository root; run folders "
        f"under `runs/`, skipped when complete, so the command resumes). Written "
        f"{datetime.datetime.now().isoformat(timespec='seconds')} on {platform.platform()}, "
        f"{os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"{'CUDA ' + torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'no GPU'}.",
        "",
        "Each run is `infogail-train experiment=<task>[_<row>] "
        f"profile={profile} seed=<s>` (listed in the wall-time table); InfoGAIL's is trained in "
        "stages, each resuming the previous stage's checkpoint after its evaluation, for the "
        "training-progress figure. The checkpoint does not hold the highway-env envs' random "
        "state, so after a resume in mid-training a staged run draws other scenarios than one "
        "uninterrupted `infogail-train` run: same config and algorithm, not the same numbers "
        "(with `--progress-points 2`, BC init and end, its one resume precedes any iteration).",
        "",
        f"Settings of profile `{profile}` by task (configs/profile/{profile}.yaml after the "
        "task's experiment preset; a task's own cuts, if any, in "
        f"configs/budget/{profile}_<task>.yaml):",
        "",
        _settings_markdown(first_configs),
        "",
    ]
    if missing:
        lines += [
            f"**A reproduction in progress:** {len(missing)} planned runs are not trained yet "
            f"and are absent from every table below: {', '.join(r.name for r in missing)} "
            "(the same command without `--results-only` trains them).",
            "",
        ]
    for task in (t for t in tasks if any(r.task == t for r in runs)):
        section = _SECTIONS[TASK_PLANS[task].table]
        with torch_threads(int(cfg.get("threads", 1))):
            lines += section(
                task,
                [r for r in runs if r.task == task],
                out=out,
                command=command,
                options=options,
                force=force,
            )
    total = time.perf_counter() - t_start
    lines += [
        "## Wall time",
        "",
        _wall_markdown(runs, trained),
        "",
        f"This call: {total:.0f} s in all; it trained {len(trained)} of the {len(runs)} runs "
        f"({t_runs:.0f} s), the rest is tables and figures. A run's train wall time is that of "
        "`run_training` up to its evaluation (the first run of a task includes recording its "
        "demonstrations; a staged InfoGAIL run's is the sum of its stages', each rebuilding its "
        "trainer); the next column adds the evaluations, for the runs this command trained.",
        "",
    ]
    path = atomic_write_text(out / "results.md", "\n".join(lines))
    _log(f"results: {path} ({total:.0f} s)")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``infogail-reproduce``."""
    parser = argparse.ArgumentParser(
        prog="infogail-reproduce", description=__doc__.split("\n")[0].split(": ", 1)[1]
    )
    parser.add_argument("--profile", required=True, choices=PROFILES, help="compute budget")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--out", default=None, help="output folder (default: docs/results/<profile>)"
    )
    parser.add_argument(
        "--data-root", default=None, help="root of the demonstration paths (default: cwd)"
    )
    parser.add_argument("--force", action="store_true", help="retrain and refit everything")
    parser.add_argument("--dry-run", action="store_true", help="print the plan, do nothing")
    parser.add_argument(
        "--progress-points",
        type=int,
        default=4,
        help="InfoGAIL evaluation points, BC init and end included (1: the end only)",
    )
    parser.add_argument(
        "--algos",
        nargs="+",
        default=None,
        choices=ROWS,
        help="train only these rows' runs (with --train-only; pass, turn: infogail gail bc; "
        "traffic: " + " ".join(TABLE2_ROWS) + ")",
    )
    parser.add_argument(
        "--train-only",
        action="store_true",
        help="train the planned runs and stop (no results.md): to share the training",
    )
    parser.add_argument(
        "--results-only",
        action="store_true",
        help="train nothing: results.md from the complete runs, the others listed as missing",
    )
    parser.add_argument("overrides", nargs="*", help="hydra overrides for every run (KEY=VALUE)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        reproduce(
            profile=args.profile,
            tasks=args.tasks,
            seeds=args.seeds,
            out=args.out,
            data_root=args.data_root,
            force=args.force,
            dry_run=args.dry_run,
            overrides=args.overrides,
            points=args.progress_points,
            algos=args.algos,
            train_only=args.train_only,
            results_only=args.results_only,
        )
    except (ReproduceError, FileNotFoundError, ValueError, KeyError) as err:
        print(f"infogail-reproduce: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

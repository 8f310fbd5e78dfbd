"""Training the planned runs: each holds its folder's file lock while it trains (processes
share the runs out), in stages that resume the previous stage's checkpoint."""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from filelock import FileLock, Timeout

from infogail_trl._threads import torch_threads
from infogail_trl.cli.train import run_training
from infogail_trl.reproduce.log import log_progress
from infogail_trl.reproduce.plan import (
    PlannedRun,
    ReproduceError,
    read_json,
    stage_config,
    write_json,
)

__all__ = ["RunHeldElsewhere", "ensure_run", "train_runs"]

MANIFEST = "reproduce.json"
#: Held (``flock``) by the process training a run, in its folder; the OS drops it when that
#: process ends, however it ends.
_LOCK = "training.lock"
#: Seconds between looks at runs that another process is training (without ``--train-only``).
_WAIT_S = 30.0


class RunHeldElsewhere(ReproduceError):
    """Another process is training this run (it holds the run folder's lock)."""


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
    ``metrics.json`` reports the run's ``train_wall_time_s``, the sum of the stages' own
    (``train_wall_time_stages_s``). ``reproduce.json`` in the folder records the wall time
    of the calls that trained it (training and evaluations; ``wall_s``), with the training
    time a checkpoint carried from a call stopped before it finished (:func:`_add_call`).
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
                    log_progress(f"{run.name}: complete, skipped ({run.run_dir / 'metrics.json'})")
            except RunHeldElsewhere as err:
                if run.name not in told:
                    log_progress(f"{err}: {'waiting for it' if wait else 'left to it'}")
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
    timing = read_json(run.run_dir / MANIFEST) or {"wall_s": 0.0}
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
        log_progress(
            f"{run.name}: training to iteration {stage} (stage {k + 1}/{len(run.stages)})"
            + (f", continuing {checkpoint}" if resume else "")
        )
        t0, trained = time.perf_counter(), True
        with torch_threads(int(run.config.get("threads", 1))):
            metrics = run_training(stage_config(run, stage, resume), run.run_dir)
        write_json(run.run_dir / MANIFEST, _add_call(timing, metrics, time.perf_counter() - t0))
        if staged:
            progress.mkdir(exist_ok=True)
            shutil.copyfile(run.run_dir / "eval_trajectories.pt", progress / f"iter_{stage}.pt")
            write_json(progress / f"iter_{stage}.json", metrics)
    if staged:
        _sum_stage_times(run)
    return trained


def _sum_stage_times(run: PlannedRun) -> None:
    """The final ``metrics.json`` (and ``report.md``) of a staged run: summed stage times."""
    from infogail_trl import evaluation

    stages = [read_json(run.run_dir / "progress" / f"iter_{k}.json") for k in run.stages]
    metrics = dict(run.metrics or {})
    metrics["train_wall_time_stages_s"] = _stage_times(stages)
    metrics["train_wall_time_s"] = round(sum(metrics["train_wall_time_stages_s"]), 2)
    metrics["progress_stages"] = list(run.stages)
    evaluation.write_report(
        run.run_dir,
        metrics=metrics,
        config_yaml=(run.run_dir / "config.yaml").read_text(),
        figures=sorted((run.run_dir / "figures").glob("*.png")),
        title=str(run.config.name),
    )


def _add_call(timing: dict[str, Any], metrics: dict[str, Any], seconds: float) -> dict[str, Any]:
    """``timing`` (a run's ``reproduce.json``) after a training call of ``seconds`` that wrote
    ``metrics``: its wall time added, and the training time a checkpoint carried that no
    finished call counted (a call stopped after its last checkpoint, then resumed).

    ``train_s`` is the run's training time that ``wall_s`` already holds (older files without
    it: taken as ``wall_s``, of finished calls only).

    >>> _add_call({"wall_s": 0.0}, {"train_wall_time_s": 9.0}, 10.0)  # a first call
    {'wall_s': 10.0, 'train_s': 9.0}
    >>> _add_call({"wall_s": 0.0},  # resumed after a stop: 30 s came from the checkpoint
    ...           {"train_wall_time_s": 39.0, "train_wall_time_carried_s": 30.0}, 10.0)
    {'wall_s': 40.0, 'train_s': 39.0}
    >>> _add_call({"wall_s": 10.0, "train_s": 9.0},  # the next stage of a staged run
    ...           {"train_wall_time_s": 18.0, "train_wall_time_carried_s": 9.0}, 10.0)
    {'wall_s': 20.0, 'train_s': 18.0}
    """
    wall = float(timing.get("wall_s", 0.0))
    counted = float(timing.get("train_s", wall))
    uncounted = max(0.0, float(metrics.get("train_wall_time_carried_s", 0.0)) - counted)
    return {
        **timing,
        "wall_s": round(wall + seconds + uncounted, 2),
        "train_s": round(float(metrics.get("train_wall_time_s", 0.0)), 2),
    }


def _stage_times(stages: list[dict[str, Any]]) -> list[float]:
    """Each stage's own wall seconds, from the stages' metrics in training order.

    A stage resumed from a checkpoint that carried the run's time reports the run's time so
    far (``train_wall_time_carried_s`` > 0), so its own is the difference from the stage
    before; one from a checkpoint that carried none (written before checkpoints kept it, or
    the first stage) reports only its own.

    >>> _stage_times([{"train_wall_time_s": 5.0}, {"train_wall_time_s": 7.0}])  # older files
    [5.0, 7.0]
    >>> _stage_times([
    ...     {"train_wall_time_s": 5.0, "train_wall_time_carried_s": 0.0},
    ...     {"train_wall_time_s": 12.0, "train_wall_time_carried_s": 5.0},
    ... ])
    [5.0, 7.0]
    """
    times, before = [], 0.0
    for stage in stages:
        total = float(stage["train_wall_time_s"])
        carried = float(stage.get("train_wall_time_carried_s", 0.0))
        times.append(round(total - before if carried > 0 else total, 2))
        before = total
    return times

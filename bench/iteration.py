"""Where a visual InfoGAIL iteration's time goes: env, features, critic, posterior, policy step.

Builds the trainer of ``infogail-train experiment=<task> profile=<profile>`` (no BC
initialisation, no evaluation: the iteration alone), runs ``--warmup`` untimed iterations, then
``--iterations`` timed ones, and prints per step the median seconds per iteration and its share
of the iteration. The collect step is split into the frozen trunk (``ResNetFeatures``, which the
env applies to the frames of all its envs at once; timed by wrapping its transform) and the rest
(highway-env, rendering, the other transforms, the policy acting; the replay buffer's
writes). The critic's warm-up
iterations (``trainer.critic_warmup_iterations``: more critic steps) are left out unless
``--with-critic-warmup``. Last, the policy step's TRPO update on one collected batch with the
authors' full-batch Fisher-vector products (``fisher_stride=1``) against the profile's
``trainer.fisher_stride``, the same batch and start point, as a ratio measured in this run.

``--run DIR`` instead reads a finished run's per-iteration step times (``logs/scalars/time/``,
logged by the trainer in every iteration) and prints the same table for that run, from the
iteration after its critic warm-up on (the trunk is then part of collect).

    .venv/bin/python bench/iteration.py --task pass --profile cpu
    .venv/bin/python bench/iteration.py --run docs/results/cpu/runs/pass_infogail/seed0
    .venv/bin/python bench/iteration.py --task turn --profile quick --iterations 2 --warmup 1
"""

from __future__ import annotations

import argparse
import copy
import csv
import os
import statistics
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from infogail_trl.cli.reproduce import PROFILES, TASKS, compose_run_config
from infogail_trl.experiment import build_trainer
from infogail_trl.transforms.resnet_features import ResNetFeatures

STEPS = ("collect", "critic", "posterior", "rewards", "policy")


class TrunkTimer:
    """Adds the wall time of every ``ResNetFeatures`` transform call in this process."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._original = ResNetFeatures._featurize_tensor

    def __enter__(self) -> TrunkTimer:
        original, timer = self._original, self

        def timed(transform: ResNetFeatures, *args: Any, **kwargs: Any) -> torch.Tensor:
            start = time.perf_counter()
            try:
                return original(transform, *args, **kwargs)
            finally:
                timer.seconds += time.perf_counter() - start

        ResNetFeatures._featurize_tensor = timed
        return self

    def __exit__(self, *exc: object) -> None:
        ResNetFeatures._featurize_tensor = self._original


def time_trpo(trainer, *, strides: Sequence[int], repeats: int = 2) -> dict[int, float]:
    """Median seconds of one TRPO update per ``fisher_stride``, on one collected batch, each from
    the same policy parameters (restored between calls)."""
    batch = trainer.collect()
    trainer.extend_generated(batch)
    trainer.compute_rewards(batch)
    with torch.no_grad():
        trainer.gae(batch)
    flat = batch.reshape(-1)
    start = copy.deepcopy(trainer.policy.state_dict())
    seconds: dict[int, list[float]] = {s: [] for s in strides}
    for _ in range(repeats):
        for stride in strides:
            trainer.policy.load_state_dict(start)
            t0 = time.perf_counter()
            trainer.trpo_update(flat, fisher_stride=stride)
            seconds[stride].append(time.perf_counter() - t0)
    trainer.policy.load_state_dict(start)
    return {s: statistics.median(v) for s, v in seconds.items()}


def _read_scalars(path: Path) -> dict[int, float]:
    with path.open() as f:
        return {int(row[0]): float(row[1]) for row in csv.reader(f) if row}


def run_times(run_dir: Path) -> tuple[dict[str, list[float]], int, int, float]:
    """``({step: seconds per iteration}, first iteration counted, frames per iteration, seconds
    of all its iterations)`` of a finished run folder, the critic's warm-up iterations left out
    of the first."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run_dir / "config.yaml")
    first = int(cfg.trainer.get("critic_warmup_iterations", 0)) + 1
    scalars = run_dir / "logs" / "scalars"
    if not (scalars / "iteration_time.csv").is_file():
        raise SystemExit(f"bench/iteration.py: {scalars / 'iteration_time.csv'} not found")
    columns = {"iteration": _read_scalars(scalars / "iteration_time.csv")}
    for step in STEPS:
        path = scalars / "time" / f"{step}.csv"
        columns[step] = _read_scalars(path) if path.is_file() else {}
    keep = sorted(i for i in columns["iteration"] if i >= first)
    rows = {name: [values.get(i, 0.0) for i in keep] for name, values in columns.items()}
    frames = _read_scalars(scalars / "frames.csv") if (scalars / "frames.csv").is_file() else {}
    per_iteration = int(frames[1]) if 1 in frames else 0
    return rows, first, per_iteration, sum(columns["iteration"].values())


def print_table(median: dict[str, float], *, split_features: bool) -> None:
    total = median["iteration"]
    print("| step | s per iteration | share |")
    print("|---|---|---|")
    collect = [("collect: env, frozen trunk, transforms, acting", median["collect"])]
    if split_features:
        collect = [
            ("collect: env, rendering, transforms, acting", median["collect"] - median["features"]),
            ("collect: frozen trunk (ResNetFeatures)", median["features"]),
        ]
    for name, seconds in (
        *collect,
        ("critic D", median["critic"]),
        ("posterior Q", median["posterior"]),
        ("rewards", median["rewards"]),
        ("policy step (TRPO + value)", median["policy"]),
        ("iteration", total),
    ):
        print(f"| {name} | {seconds:.2f} | {seconds / total:.0%} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="pass", choices=TASKS)
    parser.add_argument("--profile", default="cpu", choices=PROFILES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=3, help="timed iterations")
    parser.add_argument("--warmup", type=int, default=1, help="untimed iterations first")
    parser.add_argument("--with-critic-warmup", action="store_true")
    parser.add_argument("--run", type=Path, default=None, help="a finished run folder to read")
    parser.add_argument("overrides", nargs="*", help="hydra overrides (KEY=VALUE)")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    if args.run is not None:
        rows, first, frames, all_seconds = run_times(args.run)
        count = len(rows["iteration"])
        print(
            f"{args.run}: median over its iterations {first}-{first + count - 1} ({count}, "
            f"after the critic's warm-up) of {frames} frames each:\n"
        )
        print_table({k: statistics.median(v) for k, v in rows.items()}, split_features=False)
        print(
            f"\nall its {count + first - 1} iterations, warm-up included: "
            f"{all_seconds / 60:.1f} min (BC initialisation and evaluations aside)"
        )
        return
    overrides = ["trainer.progress_bar=false", *args.overrides]
    if not args.with_critic_warmup:
        overrides.append("trainer.critic_warmup_iterations=0")
    cfg = compose_run_config(
        args.task,
        "infogail",
        profile=args.profile,
        seed=args.seed,
        data_root=".",
        overrides=overrides,
    )
    torch.set_num_threads(int(cfg.get("threads", 1)))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"infogail-train experiment={args.task} profile={args.profile} seed={args.seed} "
        f"{' '.join(args.overrides)}: {os.cpu_count()} CPUs, {torch.get_num_threads()} torch "
        f"threads, load average at start {load:.2f}\n"
    )
    rows: dict[str, list[float]] = {name: [] for name in ("features", *STEPS, "iteration")}
    with build_trainer(cfg, evaluate=False) as trainer:
        for i in range(args.warmup + args.iterations):
            with TrunkTimer() as trunk:
                stats = trainer.train_iteration()
            if i < args.warmup:
                continue
            for step in STEPS:
                rows[step].append(float(stats.get(f"time/{step}", 0.0)))
            rows["features"].append(trunk.seconds)
            rows["iteration"].append(float(stats["iteration_time"]))
        strides = sorted({1, int(trainer.config.fisher_stride)})
        trpo = time_trpo(trainer, strides=strides) if trainer.ppo_loss is None else {}
        frames = int(trainer.config.frames_per_batch)
    median = {name: statistics.median(values) for name, values in rows.items()}
    total = median["iteration"]
    print(f"median over {args.iterations} iterations of {frames} frames each:\n")
    print_table(median, split_features=True)
    iterations = int(cfg.trainer.iterations)
    print(
        f"\n{iterations} iterations at this median: {iterations * total / 60:.1f} min (plus BC "
        "initialisation, the critic's warm-up iterations and evaluation)"
    )
    if len(trpo) == 2:
        full, ours = trpo[1], trpo[strides[-1]]
        print(
            f"\nTRPO update on one batch: fisher_stride 1 (whole batch) {full:.2f} s, "
            f"fisher_stride {strides[-1]} {ours:.2f} s: {full / ours:.1f}x faster"
        )


if __name__ == "__main__":
    main()

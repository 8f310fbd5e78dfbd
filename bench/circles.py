"""Benchmark: InfoGAIL on the three circles (not a test; it prints what it measures).

1. **Time to target**, for each policy optimiser (TRPO, PPO) and seed: wall time and env frames
   until the run reaches posterior accuracy >= 0.95 on the expert's (s, a) pairs *and* 3 of 3
   modes reproduced (``make_evaluate_fn(cfg, expert=..., full=True)`` every ``--eval-every``
   iterations). The clock starts before BC pretraining (included) and the evaluation time is
   reported apart. A run that has not reached the target after ``--max-iterations`` is reported
   as "not reached", with its best metrics.
2. **Collector overhead**: frames/s of the trainer's torchrl ``Collector`` over the
   ``TransformedEnv`` (as ``InfoGAILTrainer.collect`` uses it), of ``TransformedEnv.rollout``
   with the same policy, of a raw loop of ``CirclesEnv.step`` with the same policy (no collector,
   no transform), and of a raw ``CirclesEnv.step`` loop with random actions, measured in the same
   run, interleaved; ratios against the raw loops show what the pipeline costs.
3. **Default run**: the wall time of ``infogail-train experiment=circles`` (the README's main
   job: default config, demos recorded, training, evaluation, report), in a subprocess.

Run: ``.venv/bin/python bench/circles.py [--seeds 0 1 2] [--max-iterations 150]
[--policy-opt trpo ppo] [--parts target throughput default]``; extra hydra overrides for the
training runs go after ``--override``, e.g. ``--override trainer.critic_lr=5e-4``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl.envs import CirclesEnv
from infogail_trl.experiment import (
    build_trainer,
    compose_config,
    load_expert_demos,
    make_evaluate_fn,
)

TARGET_ACCURACY = 0.95
TARGET_MODES = 3
DEFAULT_RUN_LIMIT_S, DEFAULT_RUN_AIM_S = 300.0, 120.0


def make_cfg(overrides: list[str]) -> DictConfig:
    """The composed hydra config of ``experiment=circles`` plus ``overrides``."""
    return compose_config("experiment=circles", *overrides)


def _load() -> str:
    try:
        return "/".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


# ------------------------------------------------------------------------------ time to target
def time_to_target(
    cfg: DictConfig,
    expert: TensorDictBase,
    *,
    max_iterations: int,
    eval_every: int,
    verbose: bool = False,
) -> dict[str, Any]:
    """Train from BC until the target is met (checked every ``eval_every`` iterations)."""
    trainer = build_trainer(cfg, expert=expert, evaluate=False)
    evaluate = make_evaluate_fn(cfg, expert=expert, full=True)
    eval_time = 0.0
    best: dict[str, Any] = {"posterior_accuracy": 0.0, "modes_reproduced": 0}
    result: dict[str, Any] = {"reached": False}
    t0 = time.perf_counter()
    trainer.pretrain_bc()
    result["bc_s"] = time.perf_counter() - t0
    for it in range(1, max_iterations + 1):
        trainer.train_iteration()
        if it % eval_every and it != max_iterations:
            continue
        te = time.perf_counter()
        m = evaluate(trainer)
        eval_time += time.perf_counter() - te
        row = {
            "iteration": it,
            "frames": trainer.frames,
            "posterior_accuracy": float(m["posterior_accuracy"]),
            "modes_reproduced": int(m["modes_reproduced"]),
            "code_consistency": float(m["code_consistency"]),
        }
        if verbose:
            print("   ", row, f"{time.perf_counter() - t0:.0f} s", flush=True)
        key = (row["modes_reproduced"], row["posterior_accuracy"])
        if key >= (best["modes_reproduced"], best["posterior_accuracy"]):
            best = row
        if row["posterior_accuracy"] >= TARGET_ACCURACY and row["modes_reproduced"] >= TARGET_MODES:
            result.update(row, reached=True)
            break
    total = time.perf_counter() - t0
    result.update(
        total_s=total,
        eval_s=eval_time,
        train_s=total - eval_time,
        iterations_run=trainer.iteration,
        frames_run=trainer.frames,
        best=best,
    )
    return result


def run_targets(args: argparse.Namespace, data_root: str) -> None:
    print(
        f"\n== 1. Time to posterior accuracy >= {TARGET_ACCURACY} and {TARGET_MODES}/3 modes "
        f"(eval every {args.eval_every} it, max {args.max_iterations} it; BC included, eval "
        "time apart)"
    )
    rows = []
    for opt in args.policy_opt:
        for seed in args.seeds:
            cfg = make_cfg(
                [f"policy_opt={opt}", f"seed={seed}", f"data_root={data_root}", *args.override]
            )
            expert = load_expert_demos(cfg)
            torch.set_num_threads(1)
            r = time_to_target(
                cfg,
                expert,
                max_iterations=args.max_iterations,
                eval_every=args.eval_every,
                verbose=args.verbose,
            )
            r.update(policy_opt=opt, seed=seed)
            rows.append(r)
            _print_target_row(r)
    print("\nsummary (reached runs: median iterations / frames / train s / total s)")
    for opt in args.policy_opt:
        done = [r for r in rows if r["policy_opt"] == opt and r["reached"]]
        n = sum(r["policy_opt"] == opt for r in rows)
        if done:
            med = {
                k: statistics.median(r[k] for r in done)
                for k in ("iteration", "frames", "train_s", "total_s")
            }
            print(
                f"  {opt:5s} reached {len(done)}/{n}: {med['iteration']:.0f} it, "
                f"{med['frames']:.0f} frames, {med['train_s']:.1f} s train, "
                f"{med['total_s']:.1f} s with eval"
            )
        else:
            print(f"  {opt:5s} reached 0/{n}: not reached within {args.max_iterations} iterations")


_HEADER_PRINTED = False


def _print_target_row(r: dict[str, Any]) -> None:
    global _HEADER_PRINTED
    if not _HEADER_PRINTED:
        print(
            f"{'opt':5s} {'seed':>4s} {'reached':>9s} {'iter':>5s} {'frames':>8s} {'BC s':>5s} "
            f"{'train s':>8s} {'eval s':>7s} {'acc':>6s} {'modes':>5s} {'consist':>7s}"
        )
        _HEADER_PRINTED = True
    if r["reached"]:
        shown, status = r, "yes"
    else:
        shown, status = r["best"], "NOT (best)"
    print(
        f"{r['policy_opt']:5s} {r['seed']:4d} {status:>9s} {shown['iteration']:5d} "
        f"{shown['frames']:8d} {r['bc_s']:5.1f} {r['train_s']:8.1f} {r['eval_s']:7.1f} "
        f"{shown['posterior_accuracy']:6.3f} {shown['modes_reproduced']:5d} "
        f"{shown['code_consistency']:7.2f}",
        flush=True,
    )


# ------------------------------------------------------------------------------ throughput
def throughput(
    cfg: DictConfig, expert: TensorDictBase, *, n_envs: int, batches: int, repeats: int
) -> dict[str, float]:
    """Median frames/s of the four ways to produce ``batches`` batches of ``n_envs`` episodes."""
    horizon = int(cfg.env.horizon)
    trainer = build_trainer(cfg, expert=expert, evaluate=False)
    policy, latent = trainer.policy, trainer.latent
    tenv = trainer.env  # the TransformedEnv the collector steps
    base = CirclesEnv(batch_size=n_envs, horizon=horizon, speed=float(cfg.env.speed), seed=0)
    frames = batches * n_envs * horizon

    def collector() -> None:
        for _ in range(batches):
            trainer.collect()

    def rollout() -> None:
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for _ in range(batches):
                tenv.rollout(horizon, policy, break_when_any_done=False)

    def raw(with_policy: bool) -> None:
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for _ in range(batches):
                td = base.reset()
                code = latent.sample((n_envs,))
                for _ in range(horizon):
                    if with_policy:
                        td.set("latent", code)
                        policy(td)
                    else:
                        td.set("action", torch.empty(n_envs, 2).uniform_(-1.0, 1.0))
                    td = base.step(td).get("next")

    methods = {
        "collector (trainer.collect)": collector,
        "TransformedEnv.rollout(policy)": rollout,
        "raw CirclesEnv.step + policy": lambda: raw(True),
        "raw CirclesEnv.step + random": lambda: raw(False),
    }
    for fn in methods.values():  # warm-up
        fn()
    times: dict[str, list[float]] = {k: [] for k in methods}
    for _ in range(repeats):  # interleaved, so load changes hit every method alike
        for name, fn in methods.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: frames / statistics.median(ts) for name, ts in times.items()}


def run_throughput(args: argparse.Namespace, data_root: str) -> None:
    print(
        f"\n== 2. Frames/s: collector vs raw batched env stepping (median of {args.repeats} "
        f"interleaved repeats of {args.batches} batches of one {128}-step episode per env)"
    )
    for n in args.n_envs:
        cfg = make_cfg(
            [
                f"data_root={data_root}",
                f"env.n_envs={n}",
                f"++trainer.frames_per_batch={n * 128}",
                *args.override,
            ]
        )
        expert = load_expert_demos(cfg)
        torch.set_num_threads(1)
        fps = throughput(cfg, expert, n_envs=n, batches=args.batches, repeats=args.repeats)
        raw_policy = fps["raw CirclesEnv.step + policy"]
        raw_random = fps["raw CirclesEnv.step + random"]
        print(f"\n n_envs = {n}")
        print(f" {'method':32s} {'frames/s':>10s} {'/ raw+policy':>13s} {'/ raw+random':>13s}")
        for name, v in fps.items():
            print(f" {name:32s} {v:10.0f} {v / raw_policy:13.2f} {v / raw_random:13.2f}")
        c = fps["collector (trainer.collect)"]
        print(
            f" pipeline overhead: the collector runs at {c / raw_policy:.2f}x the raw loop with "
            f"the same policy ({raw_policy / c:.2f}x slower), {c / raw_random:.2f}x the "
            "random-action loop"
        )


# ------------------------------------------------------------------------------ default run
def run_default(args: argparse.Namespace, data_root: str) -> None:
    print("\n== 3. Default InfoGAIL circles run: infogail-train experiment=circles (subprocess)")
    run_dir = Path(data_root) / "default_run"
    script = Path(sys.executable).with_name("infogail-train")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "infogail_trl.cli.train"]
    cmd += [
        "experiment=circles",
        f"data_root={data_root}",
        f"hydra.run.dir={run_dir}",
    ]
    print(" $", " ".join(cmd))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        print(f" FAILED (exit {proc.returncode}) after {wall:.1f} s:\n{proc.stderr[-3000:]}")
        return
    metrics = json.loads((run_dir / "metrics.json").read_text())
    verdict = "under" if wall < DEFAULT_RUN_LIMIT_S else "OVER"
    aim = "met" if wall < DEFAULT_RUN_AIM_S else "missed"
    print(
        f" total wall time {wall:.1f} s ({verdict} the {DEFAULT_RUN_LIMIT_S:.0f} s limit; "
        f"{DEFAULT_RUN_AIM_S:.0f} s aim {aim}); training (demos + BC + "
        f"{metrics['iterations']} iterations) {metrics['train_wall_time_s']:.1f} s"
    )
    print(
        f" final metrics: posterior accuracy {metrics['posterior_accuracy']:.3f}, "
        f"modes reproduced {metrics['modes_reproduced']}/3, "
        f"code consistency {metrics['code_consistency']:.2f}, {metrics['env_frames']} frames"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--max-iterations", type=int, default=150)
    parser.add_argument("--eval-every", type=int, default=5)
    parser.add_argument("--policy-opt", nargs="+", choices=("trpo", "ppo"), default=["trpo", "ppo"])
    parser.add_argument(
        "--parts",
        nargs="+",
        choices=("target", "throughput", "default"),
        default=["target", "throughput", "default"],
    )
    parser.add_argument("--n-envs", type=int, nargs="+", default=[32, 256])
    parser.add_argument("--batches", type=int, default=2, help="batches per throughput repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--verbose", action="store_true", help="print every evaluation")
    parser.add_argument("--data-root", default=None, help="where demos go (default: a temp dir)")
    parser.add_argument(
        "--override", nargs="*", default=[], help="hydra overrides for every training run"
    )
    args = parser.parse_args(argv)
    # float() of a loss that still requires grad, in the trainer's statistics: harmless here
    warnings.filterwarnings("ignore", message="Converting a tensor with requires_grad=True")
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # storage-initialised messages
    if args.max_iterations < 1 or args.eval_every < 1:
        parser.error("--max-iterations and --eval-every must be >= 1")
    torch.set_num_threads(1)
    print(
        f"bench/circles.py on {platform.machine()} ({os.cpu_count()} CPUs, torch "
        f"{torch.__version__}, {torch.get_num_threads()} thread), load average {_load()}"
    )
    with tempfile.TemporaryDirectory(prefix="bench_circles_") as tmp:
        data_root = args.data_root or tmp
        if "target" in args.parts:
            run_targets(args, data_root)
        if "throughput" in args.parts:
            run_throughput(args, data_root)
        if "default" in args.parts:
            run_default(args, data_root)
    print(f"\nload average at the end {_load()}")


if __name__ == "__main__":
    main()

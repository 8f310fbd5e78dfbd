"""Benchmark: frames/s of each ``make_collector`` kind against a raw env loop (not a test).

For each env (the circles task, plus any ``--gym-env`` through torchrl's ``GymEnv`` with a
``LatentCode``), in one run: a raw loop (``policy(td)`` then ``env.step_and_maybe_reset`` in a
Python loop, frames stacked as ``env.rollout`` does, no collector) and then each collector
(``single``, ``multisync``, ``multiasync``, ``ray`` if installed) with the same policy
(``make_policy``, sampled actions as the trainer collects), the same seed and the same frames per
yielded batch. Each is built once; after its first batches (one per worker: start-up, reported
apart), ``--repeats`` runs of ``--batches`` batches are timed and the median frames/s reported,
with its ratio to the raw loop's, as a markdown table per env. The loop that consumes the batches
does nothing else: ``multiasync`` workers collect ahead while a batch is handed over, which in
training overlaps collection with the update; its batches may then come from older weights.

Run: ``.venv/bin/python bench/collectors.py [--gym-env Pendulum-v1 ...] [--workers 2]
[--repeats 3] [--batches 4] [--no-ray]``. The default (circles and Pendulum-v1, 2 workers)
takes about 2 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl.collectors import closing_collector, make_collector
from infogail_trl.envs import CirclesEnv
from infogail_trl.modules import make_policy
from infogail_trl.transforms import LatentCode

LATENT_DIM = 3
SEED = 0


def circles_env(seed: int, *, n_envs: int = 32, horizon: int = 128) -> EnvBase:
    """The circles task as the trainer steps it: 32 batched envs, 128 steps, a 3-code latent."""
    return TransformedEnv(
        CirclesEnv(batch_size=n_envs, horizon=horizon, seed=seed), LatentCode(LATENT_DIM, seed=seed)
    )


def gym_env(seed: int, *, name: str, horizon: int) -> EnvBase:
    """One gymnasium env (``GymEnv``), episodes cut at ``horizon`` steps, with a ``LatentCode``."""
    from torchrl.envs import GymEnv

    env = TransformedEnv(
        GymEnv(name), Compose(StepCounter(max_steps=horizon), LatentCode(LATENT_DIM, seed=seed))
    )
    env.set_seed(seed)
    return env


@dataclass
class Case:
    name: str
    create_env_fn: Callable[[int], EnvBase]
    policy: torch.nn.Module
    frames_per_batch: int


def make_case(name: str, create_env_fn: Callable[[int], EnvBase], episodes: int, workers: int):
    """The env's case: a policy for its specs; ``episodes`` per env and per worker per batch."""
    env = create_env_fn(SEED)
    obs = env.observation_spec["observation"]
    action = env.action_spec
    # circles: the trainer's unbounded Gaussian policy; gym: squashed into the action bounds
    bounded = not isinstance(env.base_env, CirclesEnv) and hasattr(action.space, "low")
    torch.manual_seed(SEED)
    policy = make_policy(
        observation_dim=obs.shape[-1],
        action_dim=action.shape[-1],
        latent_dim=LATENT_DIM,
        bounded=bounded,
        low=float(action.space.low.min()) if bounded else -1.0,
        high=float(action.space.high.max()) if bounded else 1.0,
    )
    horizon = env.base_env.horizon if isinstance(env.base_env, CirclesEnv) else None
    if horizon is None:
        horizon = next(t.max_steps for t in env.transform if isinstance(t, StepCounter))
    frames = workers * episodes * env.batch_size.numel() * horizon
    env.close()
    return Case(name, create_env_fn, policy, frames)


def raw_loop_batches(case: Case, *, batches: int, repeats: int) -> tuple[list[float], tuple]:
    """Seconds of each of ``repeats`` runs of ``batches`` batches in a plain Python loop."""
    env = case.create_env_fn(SEED)
    steps = case.frames_per_batch // max(env.batch_size.numel(), 1)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):

        def one_batch() -> TensorDictBase:
            td = env.reset()
            frames = []
            for _ in range(steps):
                td = case.policy(td)
                out, td = env.step_and_maybe_reset(td)
                frames.append(out)
            return torch.stack(frames, dim=-1)

        shape = tuple(one_batch().shape)  # warm-up
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(batches):
                one_batch()
            times.append(time.perf_counter() - start)
    env.close()
    return times, shape


def collector_batches(
    case: Case, kind: str, *, workers: int, batches: int, repeats: int, ray_init_config
) -> tuple[list[float], tuple, float]:
    """(seconds of each of ``repeats`` runs of ``batches`` batches, batch shape, start-up s).

    Start-up: building the collector and its first batches, one per worker (the workers
    started, the weights synced, and the batches multiasync collected ahead consumed).
    """
    start = time.perf_counter()
    n = 1 if kind == "single" else workers
    extra = {"ray_init_config": ray_init_config} if kind == "ray" else {}
    collector = make_collector(
        kind,
        create_env_fn=case.create_env_fn,
        policy=case.policy,
        frames_per_batch=case.frames_per_batch,
        num_workers=n,
        seed=SEED,
        **extra,
    )
    with closing_collector(collector):
        iterator = iter(collector)
        shape = tuple(next(iterator).shape)
        for _ in range(n - 1):
            next(iterator)
        startup = time.perf_counter() - start
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(batches):
                next(iterator)
            times.append(time.perf_counter() - start)
    return times, shape, startup


def run_case(
    case: Case, kinds: list[str], *, workers: int, repeats: int, batches: int, ray_init_config
) -> str:
    """The markdown table of ``case``: the raw loop first, then each collector."""
    frames = case.frames_per_batch * batches
    times, shape = raw_loop_batches(case, batches=batches, repeats=repeats)
    raw_fps = statistics.median(frames / t for t in times)
    rows = [("raw env loop", 1, shape, None, raw_fps)]
    for kind in kinds:
        times, shape, startup = collector_batches(
            case,
            kind,
            workers=workers,
            batches=batches,
            repeats=repeats,
            ray_init_config=ray_init_config,
        )
        fps = statistics.median(frames / t for t in times)
        rows.append((kind, 1 if kind == "single" else workers, shape, startup, fps))
    lines = [
        f"### {case.name}: {case.frames_per_batch} frames per batch",
        "",
        "| collector | workers | batch shape | start-up (s) | frames/s | vs raw loop |",
        "|---|---|---|---|---|---|",
    ]
    for kind, n, shape, startup, fps in rows:
        up = "-" if startup is None else f"{startup:.1f}"
        lines.append(f"| {kind} | {n} | {list(shape)} | {up} | {fps:,.0f} | {fps / raw_fps:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gym-env", nargs="*", default=["Pendulum-v1"], help="gymnasium ids")
    parser.add_argument("--gym-horizon", type=int, default=200, help="steps per gym episode")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batches", type=int, default=4, help="timed batches per measure")
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray collector")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")

    kinds = ["single", "multisync", "multiasync"]
    ray_init_config = None
    if not args.no_ray:
        try:
            import ray
        except ImportError:
            print("ray not installed (pip install -e '.[distributed]'): no Ray collector\n")
        else:
            kinds.append("ray")
            # one local Ray instance for the whole run (each collector then joins it)
            ray.init(
                num_cpus=args.workers,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
            )
            ray_init_config = {}

    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"load average at start {load[0]:.2f} (shared machine: other jobs run alongside); "
        f"torch {torch.__version__}, 1 thread per process; median of {args.repeats} measures "
        f"of {args.batches} batches\n"
    )
    cases = [make_case("circles (CirclesEnv x 32, 128 steps)", circles_env, 1, args.workers)]
    for name in args.gym_env:
        fn = _GymFactory(name, args.gym_horizon)
        cases.append(make_case(f"{name} (GymEnv, {args.gym_horizon} steps)", fn, 2, args.workers))
    started = time.perf_counter()
    for case in cases:
        print(
            run_case(
                case,
                kinds,
                workers=args.workers,
                repeats=args.repeats,
                batches=args.batches,
                ray_init_config=ray_init_config,
            )
        )
        print()
    print(f"total {time.perf_counter() - started:.0f} s")
    if ray_init_config is not None:
        import ray

        ray.shutdown()


class _GymFactory:
    """Picklable ``seed -> gym_env(seed, name=..., horizon=...)`` for the workers."""

    def __init__(self, name: str, horizon: int) -> None:
        self.name, self.horizon = name, horizon

    def __call__(self, seed: int) -> EnvBase:
        return gym_env(seed, name=self.name, horizon=self.horizon)


if __name__ == "__main__":
    main()

"""Benchmark: driving scenarios' env steps/s (with and without frames) and frames/s through each
collector, against raw env loops with the same policy measured in the same run (not a test).

Rows, one run, one scenario (``--env``), every loop with the same policy:

- *gymnasium loop*: ``gym.make(id)`` stepped in a Python loop, the policy called on each step's
  ``aux`` (a TensorDict of one step): the env alone, the baseline of the ratios;
- *gymnasium loop, no frames*: the same with highway-env's frame rendering stubbed out
  (``EnvViewer.display`` does nothing and ``get_image`` returns a constant frame), so the
  difference is what the frames cost;
- *torchrl GymEnv loop*: torchrl's ``GymEnv``, no transform (the wrapper's cost);
- *task env loop*: the task's env (``make_driving_env``: ``GymEnv`` + ``PermuteTransform`` +
  ``Resize`` to ``pixels_small``) + ``LatentCode``, stepped with ``step_and_maybe_reset``
  and stacked as ``env.rollout`` does: the pipeline without a collector;
- each collector of ``infogail_trl.collectors.make_collector`` on the task env: ``single``,
  ``multisync`` with 1 and with 2 workers (``--workers``).

Every batch is ``--episodes`` whole episodes per worker (reset at its start, as the collectors
do). The policy is the project's ``make_policy`` on ``aux`` + latent (MLP 128-128, TanhNormal,
sampled as the trainer collects) with its last layer set to brake gently and steer straight
(``--brake``), so that episodes run to their horizon instead of ending in a crash: the rows
compare the per-step pipeline, not reset counts. After ``--warmup`` batches, ``--repeats``
runs of ``--batches`` batches are timed; the median frames/s is reported, with its ratio to
the gymnasium loop's (measured first and again last, the mean of both: the load of a shared
machine drifts) and to the task env loop's. A last table times the per-step pieces
(rendering, aux/ego vector, frame permute and resize, the policy) in microseconds.

Run: ``nice -n 10 .venv/bin/python bench/driving.py --env pass`` (about 2 minutes on 2 shared
cores). ``--env`` takes ``pass``, ``turn``, ``traffic`` or their gymnasium ids.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl.collectors import closing_collector, make_collector
from infogail_trl.modules import make_policy
from infogail_trl.transforms import LatentCode

LATENT_DIM = 2
SEED = 0
SCENARIOS = {"pass": "infogail_trl/Pass-v0", "turn": "infogail_trl/Turn-v0"}
SCENARIOS["traffic"] = "infogail_trl/Traffic-v0"


def scenario_name(env: str) -> str:
    """``"pass"`` for ``"pass"`` or ``"infogail_trl/Pass-v0"`` (likewise turn, traffic)."""
    for name, gym_id in SCENARIOS.items():
        if env in (name, gym_id):
            return name
    raise SystemExit(
        f"bench/driving.py: --env must be one of {sorted(SCENARIOS)} or their gymnasium ids "
        f"{sorted(SCENARIOS.values())}, got {env!r}"
    )


class TaskEnvFn:
    """Picklable ``seed -> TransformedEnv(make_driving_env(...), LatentCode)`` for the workers."""

    def __init__(self, scenario: str, config: dict[str, Any]) -> None:
        self.scenario, self.config = scenario, dict(config)

    def __call__(self, seed: int) -> EnvBase:
        from infogail_trl.tasks.driving import make_driving_env

        env = make_driving_env(self.scenario, config=self.config, seed=seed)
        env.append_transform(LatentCode(LATENT_DIM, seed=seed))
        return env


def bench_policy(*, brake: float) -> torch.nn.Module:
    """``make_policy`` on aux + latent whose mean action is ``[-brake, 0]`` (small noise)."""
    torch.manual_seed(SEED)
    policy = make_policy(
        observation_dim=6,
        observation_key="aux",
        action_dim=2,
        latent_dim=LATENT_DIM,
        bounded=True,
        log_std=-4.0,
    )
    last = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(0.0)
        last.bias.copy_(torch.tensor([math.atanh(-brake), 0.0]))
    return policy


def _timed(run_batch: Callable[[], Any], *, warmup: int, repeats: int, batches: int):
    """Seconds of each of ``repeats`` runs of ``batches`` calls, after ``warmup`` calls."""
    # torchrl's multi-process collectors raise this process's torch thread count when they
    # start or shut down; more than one thread on a loaded 2-core machine slows small ops ~10x
    torch.set_num_threads(1)
    for _ in range(warmup):
        run_batch()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(batches):
            run_batch()
        times.append(time.perf_counter() - start)
    return times


@contextmanager
def no_frames(shape: tuple[int, int, int]):
    """Stub out highway-env's rendering: ``display`` does nothing, ``get_image`` is constant."""
    from highway_env.envs.common.graphics import EnvViewer

    frame = np.full(shape, 100, dtype=np.uint8)
    display, get_image = EnvViewer.display, EnvViewer.get_image
    EnvViewer.display = lambda self: None
    EnvViewer.get_image = lambda self: frame
    try:
        yield
    finally:
        EnvViewer.display, EnvViewer.get_image = display, get_image


def gym_loop(gym_id: str, config: dict, policy, *, frames: int, **timing) -> tuple[list, dict]:
    """The plain gymnasium loop: ``frames`` steps per batch, reset at each batch and episode end."""
    import gymnasium as gym

    import infogail_trl.envs  # noqa: F401  (registers the ids)

    env = gym.make(gym_id, config=config)
    latent = torch.eye(LATENT_DIM)[0]
    stats = {"episodes": 0, "steps": 0}

    def act(obs) -> np.ndarray:
        td = TensorDict(aux=torch.from_numpy(obs["aux"]), latent=latent)
        return policy(td)["action"].numpy()

    def one_batch() -> None:
        obs, _ = env.reset()
        for _ in range(frames):
            obs, _, terminated, truncated, _ = env.step(act(obs))
            stats["steps"] += 1
            if terminated or truncated:
                stats["episodes"] += 1
                obs, _ = env.reset()

    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        times = _timed(one_batch, **timing)
    env.close()
    return times, stats


def torchrl_loop(make_env: Callable[[], EnvBase], policy, *, frames: int, **timing) -> list:
    """``policy`` then ``step_and_maybe_reset`` in a loop, stacked as ``env.rollout`` does."""
    env = make_env()

    def one_batch() -> TensorDictBase:
        td = env.reset()
        out = []
        for _ in range(frames):
            td = policy(td)
            step, td = env.step_and_maybe_reset(td)
            out.append(step)
        return torch.stack(out, dim=-1)

    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        times = _timed(one_batch, **timing)
    env.close()
    return times


def collector_loop(kind: str, env_fn: TaskEnvFn, policy, *, workers: int, frames: int, **timing):
    """(seconds per timed run, start-up seconds) of one ``make_collector`` kind."""
    start = time.perf_counter()
    collector = make_collector(
        kind,
        create_env_fn=env_fn,
        policy=policy,
        frames_per_batch=frames * workers,
        num_workers=workers,
        seed=SEED,
    )
    with closing_collector(collector):
        iterator = iter(collector)
        next(iterator)
        startup = time.perf_counter() - start
        times = _timed(lambda: next(iterator), **timing)
    return times, startup


def pieces(scenario: str, config: dict, policy, *, calls: int = 200) -> list[tuple[str, float]]:
    """Microseconds per call of each per-step piece, on one env after a few steps."""
    torch.set_num_threads(1)
    import gymnasium as gym
    from torchrl.envs import PermuteTransform, Resize

    from infogail_trl.envs.driving import _ego

    env = gym.make(SCENARIOS[scenario], config=config)
    env.reset(seed=SEED)
    for _ in range(5):
        env.step(np.array([-0.3, 0.0], dtype=np.float32))
    base = env.unwrapped
    obs_type = base.observation_type
    viewer, vehicle = obs_type.viewer, base.vehicle

    def us(fn: Callable[[], Any]) -> float:
        fn()
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        return (time.perf_counter() - start) / calls * 1e6

    obs = obs_type.observe()
    pixels = torch.from_numpy(obs["pixels"])
    permute = PermuteTransform((-1, -3, -2), in_keys=["pixels"])
    resize = Resize(50, 50, in_keys=["pixels"], out_keys=["pixels_small"])
    chw = permute._apply_transform(pixels)
    policy_td = TensorDict(aux=torch.from_numpy(obs["aux"]), latent=torch.eye(LATENT_DIM)[0])
    rows = [
        ("env.step (simulation + observation)", us(lambda: base.step(np.zeros(2, np.float32)))),
        ("viewer.display (draw the frame)", us(viewer.display)),
        ("viewer.get_image (copy it out)", us(viewer.get_image)),
        ("aux + ego vectors", us(lambda: (_ego(base, vehicle), vehicle.speed / 30.0))),
        ("whole observe()", us(obs_type.observe)),
        ("PermuteTransform [H,W,3]->[3,H,W]", us(lambda: permute._apply_transform(pixels))),
        ("Resize to 50x50 (pixels_small)", us(lambda: resize._apply_transform(chw))),
        ("policy (MLP + TanhNormal sample)", us(lambda: policy(policy_td.clone()))),
    ]
    env.close()
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="pass", help="pass, turn, traffic or a gymnasium id")
    parser.add_argument("--width", type=int, default=200, help="frame width (default 200)")
    parser.add_argument("--height", type=int, default=110, help="frame height (default 110)")
    parser.add_argument("--horizon", type=int, default=100, help="steps per episode")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per worker per batch")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batches", type=int, default=2, help="timed batches per measure")
    parser.add_argument("--warmup", type=int, default=1, help="untimed batches first")
    parser.add_argument("--brake", type=float, default=0.5, help="the policy's mean braking")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    scenario = scenario_name(args.env)
    gym_id = SCENARIOS[scenario]
    config = {
        "observation": {"width": args.width, "height": args.height},
        "duration": args.horizon / 10,
    }
    policy = bench_policy(brake=args.brake)
    frames = args.episodes * args.horizon
    timing = {"warmup": args.warmup, "repeats": args.repeats, "batches": args.batches}
    env_fn = TaskEnvFn(scenario, config)

    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load "
        f"average at start {load[0]:.2f} (shared machine: other jobs run alongside); torch "
        f"{torch.__version__}, 1 thread per process. {gym_id}, frames {args.height}x"
        f"{args.width}, {args.horizon} steps per episode, {args.episodes} episodes per worker "
        f"per batch; median of {args.repeats} measures of {args.batches} batches\n"
    )
    started = time.perf_counter()
    rows: list[tuple[str, int, float, float | None]] = []  # name, workers, frames/s, start-up

    times, stats = gym_loop(gym_id, config, policy, frames=frames, **timing)

    def fps_of(times: list[float], workers: int = 1) -> float:
        return statistics.median(frames * workers * args.batches / t for t in times)

    gym_fps = fps_of(times)
    rows.append(("gymnasium loop (frames)", 1, gym_fps, None))
    mean_len = stats["steps"] / max(stats["episodes"], 1)
    with no_frames((args.height, args.width, 3)):
        times, _ = gym_loop(gym_id, config, policy, frames=frames, **timing)
    rows.append(("gymnasium loop, no frames", 1, fps_of(times), None))

    def plain_gym_env() -> EnvBase:
        from infogail_trl.tasks.driving import _gym_env

        env = _gym_env(gym_id, config)
        env.set_seed(SEED)
        return TransformedEnv(env, LatentCode(LATENT_DIM, seed=SEED))

    times = torchrl_loop(plain_gym_env, policy, frames=frames, **timing)
    rows.append(("torchrl GymEnv loop (+ LatentCode)", 1, fps_of(times), None))
    times = torchrl_loop(lambda: env_fn(SEED), policy, frames=frames, **timing)
    task_fps = fps_of(times)
    rows.append(("task env loop (+ Permute, Resize)", 1, task_fps, None))

    for kind, workers in (("single", 1), ("multisync", 1), ("multisync", args.workers)):
        times, startup = collector_loop(
            kind, env_fn, policy, workers=workers, frames=frames, **timing
        )
        fps = fps_of(times, workers)
        rows.append((f"collector {kind}", workers, fps, startup))

    # the baseline again at the end: the load of a shared machine drifts during the run
    times, _ = gym_loop(gym_id, config, policy, frames=frames, **timing)
    rows.append(("gymnasium loop (frames), again at the end", 1, fps_of(times), None))
    gym_fps = statistics.mean([rows[0][2], rows[-1][2]])

    print(f"### {gym_id}: env steps/s and frames/s (mean episode length {mean_len:.0f} steps)\n")
    print(
        "ratios against the mean of the two gymnasium loops with frames "
        f"({gym_fps:,.0f} frames/s) and against the task env loop\n"
    )
    print("| loop | workers | start-up (s) | frames/s | vs gymnasium loop | vs task env loop |")
    print("|---|---|---|---|---|---|")
    for name, workers, fps, startup in rows:
        up = "-" if startup is None else f"{startup:.1f}"
        print(
            f"| {name} | {workers} | {up} | {fps:,.0f} | {fps / gym_fps:.2f} | "
            f"{fps / task_fps:.2f} |"
        )
    single = next(fps for name, _, fps, _ in rows if name == "collector single")
    verdict = "meets" if single / gym_fps >= 0.85 else "MISSES"
    print(
        f"\nsingle collector / gymnasium loop = {single / gym_fps:.2f} ({verdict} the >= 0.85 "
        f"target: pipeline overhead {100 * (1 - single / gym_fps):.0f} %)\n"
    )
    print("### per-step pieces (microseconds per call, one process)\n")
    print("| piece | us per call |")
    print("|---|---|")
    for name, value in pieces(scenario, config, policy):
        print(f"| {name} | {value:,.0f} |")
    print(f"\ntotal {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()

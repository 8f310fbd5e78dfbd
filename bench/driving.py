"""Benchmark: driving scenarios' env steps/s (with and without frames) and frames/s through each
collector, against raw env loops with the same policy measured in the same run (not a test).

Rows, one run, one scenario (``--env``), ``--envs`` envs per worker (default 10, the env batch of
the pass and turn presets), every loop with the same policy:

- *gymnasium loop*: ``--envs`` ``gym.make(id)`` envs stepped in a Python loop, the policy
  called once per step on the stacked ``aux`` of all envs (a TensorDict of one step): the envs
  alone, the baseline of the ratios;
- *gymnasium loop, no frames*: the same with highway-env's frame rendering stubbed out
  (``EnvViewer.display`` does nothing and ``get_image`` returns a constant frame), so the
  difference is what the frames cost;
- *torchrl GymWrapper(SyncVectorEnv) loop*: the envs in gymnasium's ``SyncVectorEnv`` through
  torchrl's ``GymWrapper`` + ``LatentCode``, no transform (the wrapper's cost);
- *task env loop*: the task's env (``make_driving_env(batch_size=envs)``: that vector env +
  ``FrameResize`` to ``pixels_small``) + ``LatentCode``, stepped with ``step_and_maybe_reset`` and
  stacked as ``env.rollout`` does: the pipeline without a collector;
- *task env loop on a SerialEnv of GymEnvs*: the same transforms on torchrl's ``SerialEnv`` of one
  ``GymEnv`` per env (the env batch before the vector env), and *before*: that ``SerialEnv`` with
  the earlier frames and transforms (``[H, W, 3]`` frames, ``PermuteTransform`` and torchrl's
  ``Resize``), for comparison;
- each collector of ``infogail_trl.collectors.make_collector`` on the task env: ``single``,
  ``multisync`` with 1 and with 2 workers (``--workers``).

Every batch is ``--episodes`` whole episodes per env (reset at its start, as the collectors
do). The policy is the project's ``make_policy`` on ``aux`` + latent (MLP 128-128, TanhNormal,
sampled as the trainer collects) with its last layer set to brake gently and steer straight
(``--brake``), so that episodes run to their horizon instead of ending in a crash: the rows
compare the per-step pipeline, not reset counts. The loops take turns: after ``--warmup``
batches of each, ``--repeats`` rounds time ``--batches`` batches of every loop in turn (the
in-process loops and the single collector together; each multi-process collector later, in
turns with a gymnasium loop of its own), so that each ratio to the gymnasium loop compares two
loops measured seconds, not minutes, apart under the same load of a shared machine: the table
gives the median frames/s and the median over rounds of that per-round ratio. A last table
times the per-step pieces (rendering, the frame copy in each layout, aux/ego vector, the 50x50
resize with ``FrameResize`` and with torchrl's ``Resize``, the policy) in microseconds, each the
best of several rounds (the least disturbed by other jobs).

Run: ``nice -n 10 .venv/bin/python bench/driving.py --env pass`` (5 rounds; about 5 minutes on
2 cores shared with load average 4-7). On a shared machine, more and shorter rounds give
steadier ratios: ``--episodes 1 --repeats 30`` (about 9 minutes there). ``--env`` takes
``pass``, ``turn``, ``traffic`` or their gymnasium ids.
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
from contextlib import ExitStack, contextmanager
from functools import partial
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
    """Picklable ``seed -> TransformedEnv(make_driving_env(...), LatentCode)`` for the workers:
    a batch of ``envs`` envs (gymnasium's ``SyncVectorEnv`` in ``GymWrapper``), as training."""

    def __init__(self, scenario: str, config: dict[str, Any], *, envs: int) -> None:
        self.scenario, self.config, self.envs = scenario, dict(config), int(envs)

    def __call__(self, seed: int) -> EnvBase:
        from infogail_trl.tasks.driving import make_driving_env

        env = make_driving_env(self.scenario, config=self.config, seed=seed, batch_size=self.envs)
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


def interleaved(
    loops: dict[str, Callable[[], Any]], *, warmup: int, repeats: int, batches: int
) -> dict[str, list[float]]:
    """Seconds of ``batches`` calls of each loop, per round: the loops take turns in each of
    ``repeats`` rounds (after ``warmup`` calls of each), so that a ratio of two loops measured
    in the same round sees the same load of a shared machine."""
    # torchrl's multi-process collectors raise this process's torch thread count when they
    # start or shut down; more than one thread on a loaded 2-core machine slows small ops ~10x
    torch.set_num_threads(1)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for run_batch in loops.values():
            for _ in range(warmup):
                run_batch()
        times: dict[str, list[float]] = {name: [] for name in loops}
        for _ in range(repeats):
            for name, run_batch in loops.items():
                start = time.perf_counter()
                for _ in range(batches):
                    run_batch()
                times[name].append(time.perf_counter() - start)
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


def gym_loop(
    gym_id: str, config: dict, policy, *, envs: int, frames: int, stats: dict | None = None
) -> tuple[Callable[[], None], Callable[[], None]]:
    """``(one_batch, close)`` of the plain gymnasium loop over ``envs`` envs: per step, one
    policy call on the stacked ``aux`` of all envs, then each env stepped in turn (reset at its
    episode end): ``frames`` steps of each env per batch, every env reset at the batch start;
    ``stats`` counts its ``episodes`` and ``steps``."""
    import gymnasium as gym

    import infogail_trl.envs  # noqa: F401  (registers the ids)

    env_list = [gym.make(gym_id, config=config) for _ in range(envs)]
    latent = torch.eye(LATENT_DIM)[0].expand(envs, LATENT_DIM)
    stats = {"episodes": 0, "steps": 0} if stats is None else stats

    def act(observations: list) -> np.ndarray:
        aux = torch.from_numpy(np.stack([o["aux"] for o in observations]))
        return policy(TensorDict(aux=aux, latent=latent, batch_size=[envs]))["action"].numpy()

    def one_batch() -> None:
        observations = [env.reset()[0] for env in env_list]
        for _ in range(frames):
            actions = act(observations)
            for i, env in enumerate(env_list):
                observations[i], _, terminated, truncated, _ = env.step(actions[i])
                stats["steps"] += 1
                if terminated or truncated:
                    stats["episodes"] += 1
                    observations[i], _ = env.reset()

    def close() -> None:
        for env in env_list:
            env.close()

    return one_batch, close


def torchrl_loop(
    make_env: Callable[[], EnvBase], policy, *, frames: int
) -> tuple[Callable[[], TensorDictBase], Callable[[], None]]:
    """``(one_batch, close)``: ``policy`` then ``step_and_maybe_reset`` in a loop, stacked as
    ``env.rollout`` does."""
    env = make_env()

    def one_batch() -> TensorDictBase:
        td = env.reset()
        out = []
        for _ in range(frames):
            td = policy(td)
            step, td = env.step_and_maybe_reset(td)
            out.append(step)
        return torch.stack(out, dim=-1)

    return one_batch, env.close


def collector_loop(
    kind: str, env_fn: TaskEnvFn, policy, *, workers: int, frames: int, stack: ExitStack
) -> tuple[Callable[[], TensorDictBase], float]:
    """``(next batch, start-up seconds)`` of one ``make_collector`` kind, shut down by ``stack``:
    ``frames`` steps of each env of each worker per batch."""
    start = time.perf_counter()
    collector = make_collector(
        kind,
        create_env_fn=env_fn,
        policy=policy,
        frames_per_batch=frames * env_fn.envs * workers,
        num_workers=workers,
        seed=SEED,
    )
    stack.enter_context(closing_collector(collector))
    iterator = iter(collector)
    next(iterator)
    return partial(next, iterator), time.perf_counter() - start


def pieces(
    scenario: str, config: dict, policy, *, calls: int = 10, rounds: int = 20
) -> list[tuple[str, float]]:
    """Microseconds per call of each per-step piece, on one env after a few steps (the best of
    ``rounds`` rounds of ``calls`` calls)."""
    torch.set_num_threads(1)
    import gymnasium as gym
    from torchrl.envs import Resize

    from infogail_trl.envs.driving import _ego
    from infogail_trl.tasks.driving import FrameResize

    env = gym.make(SCENARIOS[scenario], config=config)
    env.reset(seed=SEED)
    for _ in range(5):
        env.step(np.array([-0.3, 0.0], dtype=np.float32))
    base = env.unwrapped
    obs_type = base.observation_type
    viewer, vehicle = obs_type.viewer, base.vehicle

    def us(fn: Callable[[], Any]) -> float:
        fn()
        best = math.inf
        for _ in range(rounds):
            start = time.perf_counter()
            for _ in range(calls):
                fn()
            best = min(best, (time.perf_counter() - start) / calls * 1e6)
        return best

    obs = obs_type.observe()
    chw = torch.from_numpy(obs["pixels"])
    image = viewer.get_image()
    small = {"in_keys": ["pixels"], "out_keys": ["pixels_small"]}
    frame_resize, torchrl_resize = FrameResize(50, 50, **small), Resize(50, 50, **small)
    policy_td = TensorDict(aux=torch.from_numpy(obs["aux"]), latent=torch.eye(LATENT_DIM)[0])
    rows = [
        ("env.step (simulation + observation)", us(lambda: base.step(np.zeros(2, np.float32)))),
        ("viewer.display (draw the frame)", us(viewer.display)),
        ("viewer.get_image (pygame's [W,H,3] array)", us(viewer.get_image)),
        (
            "frame copy to [3,H,W] (layout CHW, the default)",
            us(lambda: np.ascontiguousarray(image.transpose(2, 0, 1))),
        ),
        ("frame copy to [H,W,3] (layout HWC)", us(lambda: np.ascontiguousarray(image))),
        ("aux + ego vectors", us(lambda: (_ego(base, vehicle), vehicle.speed / 30.0))),
        ("whole observe()", us(obs_type.observe)),
        (
            "FrameResize to 50x50 (pixels_small, uint8)",
            us(lambda: frame_resize._apply_transform(chw)),
        ),
        (
            "torchrl Resize to 50x50 (float round trip)",
            us(lambda: torchrl_resize._apply_transform(chw)),
        ),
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
    parser.add_argument("--episodes", type=int, default=2, help="episodes per env per batch")
    parser.add_argument(
        "--envs", type=int, default=10, help="envs per worker (the pass/turn presets' n_envs: 10)"
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5, help="rounds of the loops in turn")
    parser.add_argument("--batches", type=int, default=1, help="timed batches per loop a round")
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
    envs = args.envs
    env_fn = TaskEnvFn(scenario, config, envs=envs)

    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load "
        f"average at start {load[0]:.2f} (shared machine: other jobs run alongside); torch "
        f"{torch.__version__}, 1 thread per process. {gym_id}, frames {args.height}x"
        f"{args.width}, {args.horizon} steps per episode, {envs} envs per worker, "
        f"{args.episodes} episodes per env per batch; {args.repeats} rounds of {args.batches} "
        "batches per loop\n"
    )
    started = time.perf_counter()
    stats = {"episodes": 0, "steps": 0}

    def plain_vector_env() -> EnvBase:
        from infogail_trl.tasks.driving import _vector_env

        env = _vector_env(gym_id, config, envs)
        env.set_seed(SEED)
        return TransformedEnv(env, LatentCode(LATENT_DIM, seed=SEED))

    def serial_env(layout: str) -> EnvBase:
        from torchrl.envs import GymEnv, SerialEnv

        frames_config = {**config, "observation": {**config["observation"], "layout": layout}}
        env = SerialEnv(envs, partial(GymEnv, gym_id, config=frames_config))
        env.set_seed(SEED)
        return env

    def task_env_serial() -> EnvBase:
        from infogail_trl.tasks.driving import driving_transforms

        env = TransformedEnv(serial_env("CHW"), driving_transforms(small_size=50))
        env.append_transform(LatentCode(LATENT_DIM, seed=SEED))
        return env

    def task_env_before() -> EnvBase:
        from torchrl.envs import Compose, PermuteTransform, Resize

        small = Resize(50, 50, in_keys=["pixels"], out_keys=["pixels_small"])
        permute = PermuteTransform((-1, -3, -2), in_keys=["pixels"])
        latent = LatentCode(LATENT_DIM, seed=SEED)
        return TransformedEnv(serial_env("HWC"), Compose(permute, small, latent))

    def without_frames(run_batch: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            with no_frames((args.height, args.width, 3)):
                run_batch()

        return run

    # name -> (workers, seconds per round, gymnasium loop seconds in the same rounds, start-up)
    rows: dict[str, tuple[int, list[float], list[float], float | None]] = {}
    with ExitStack() as stack:
        gym_batch, close = gym_loop(gym_id, config, policy, envs=envs, frames=frames, stats=stats)
        stack.callback(close)
        loops = {"gymnasium loop (frames)": gym_batch}
        no_frames_batch, close = gym_loop(gym_id, config, policy, envs=envs, frames=frames)
        stack.callback(close)
        loops["gymnasium loop, no frames"] = without_frames(no_frames_batch)
        for name, make in (
            ("torchrl GymWrapper(SyncVectorEnv) loop (+ LatentCode)", plain_vector_env),
            ("task env loop (+ FrameResize)", lambda: env_fn(SEED)),
            ("task env loop on a SerialEnv of GymEnvs", task_env_serial),
            ("task env loop, before (SerialEnv, [H,W,3] + Permute + Resize)", task_env_before),
        ):
            loops[name], close = torchrl_loop(make, policy, frames=frames)
            stack.callback(close)
        single, startup = collector_loop(
            "single", env_fn, policy, workers=1, frames=frames, stack=stack
        )
        loops["collector single"] = single
        times = interleaved(loops, **timing)
        gym_times = times["gymnasium loop (frames)"]
        for name, seconds in times.items():
            rows[name] = (1, seconds, gym_times, startup if name == "collector single" else None)
    for kind, workers in (("multisync", 1), ("multisync", args.workers)):
        with ExitStack() as stack:  # one multi-process collector at a time, beside the baseline
            gym_batch, close = gym_loop(gym_id, config, policy, envs=envs, frames=frames)
            stack.callback(close)
            batch, startup = collector_loop(
                kind, env_fn, policy, workers=workers, frames=frames, stack=stack
            )
            times = interleaved({"gym": gym_batch, kind: batch}, **timing)
            name = f"collector {kind}, {workers} worker{'s' * (workers > 1)}"
            rows[name] = (workers, times[kind], times["gym"], startup)

    def fps(seconds: list[float], workers: int = 1) -> list[float]:
        return [frames * envs * workers * args.batches / t for t in seconds]

    def paired(name: str) -> float:
        """Median over rounds of this loop's frames/s over the gymnasium loop's in that round."""
        workers, seconds, gym_seconds, _ = rows[name]
        mine, gym = fps(seconds, workers), fps(gym_seconds)
        return statistics.median(a / b for a, b in zip(mine, gym, strict=True))

    task_fps = statistics.median(fps(rows["task env loop (+ FrameResize)"][1]))
    mean_len = stats["steps"] / max(stats["episodes"], 1)
    print(f"### {gym_id}: env steps/s and frames/s (mean episode length {mean_len:.0f} steps)\n")
    print(
        "frames/s: the median over rounds; vs gymnasium loop: the median over rounds of the "
        "ratio to the gymnasium loop with frames measured in the same round (the rows below the "
        "single collector have their own gymnasium loop, run in turns with them); vs task env "
        "loop: the ratio of medians\n"
    )
    print("| loop | workers | start-up (s) | frames/s | vs gymnasium loop | vs task env loop |")
    print("|---|---|---|---|---|---|")
    for name, (workers, seconds, _, startup) in rows.items():
        up = "-" if startup is None else f"{startup:.1f}"
        median_fps = statistics.median(fps(seconds, workers))
        print(
            f"| {name} | {workers} | {up} | {median_fps:,.0f} | {paired(name):.2f} | "
            f"{median_fps / task_fps:.2f} |"
        )
    single = paired("collector single")
    verdict = "meets" if single >= 0.85 else "MISSES"
    print(
        f"\nsingle collector / gymnasium loop = {single:.2f} ({verdict} the >= 0.85 target: "
        f"pipeline overhead {100 * (1 - single):.0f} %)\n"
    )
    print("### per-step pieces (microseconds per call, one process)\n")
    print("| piece | us per call |")
    print("|---|---|")
    for name, value in pieces(scenario, config, policy):
        print(f"| {name} | {value:,.0f} |")
    print(f"\ntotal {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()

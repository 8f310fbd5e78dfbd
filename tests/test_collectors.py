"""``make_collector``: batch layout, whole episodes, worker seeding, weight pushes and shutdown.

The multi-process collectors start two spawned workers each (a few seconds); the Ray test starts
a local two-CPU Ray instance and is skipped when ray is not installed.
"""

from __future__ import annotations

import datetime
import functools
import multiprocessing
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv

from infogail_trl.collectors import (
    COLLECTORS,
    closing_collector,
    episode_batch_frames,
    make_collector,
)
from infogail_trl.envs import CirclesEnv
from infogail_trl.modules import make_policy
from infogail_trl.transforms import LatentCode

N_ENVS, HORIZON, SEED = 4, 8, 5
EPISODES = 2  # per env and per worker in each batch
WORKER_FRAMES = EPISODES * N_ENVS * HORIZON
KEYS = ["observation", "action", "latent", "loc", ("next", "observation"), ("next", "done")]


def circles_env(seed: int, *, n_envs: int = N_ENVS, horizon: int = HORIZON) -> EnvBase:
    return TransformedEnv(
        CirclesEnv(batch_size=n_envs, horizon=horizon, seed=seed), LatentCode(3, seed=seed)
    )


def new_policy() -> torch.nn.Module:
    torch.manual_seed(0)
    return make_policy(observation_dim=10, action_dim=2, latent_dim=3)


def set_loc_bias(policy: torch.nn.Module, value: float) -> None:
    """Make the policy's mean action ``value`` everywhere, with new tensors (not in place).

    Parameters the workers share with this process (torchrl's shared-memory scheme) are left
    behind, so the workers see the new values only through ``update_policy_weights_``.
    """
    params = list(policy.parameters())
    for p in params:
        p.data = torch.zeros_like(p.data)
    params[-1].data = torch.full_like(params[-1].data, value)


def assert_whole_episodes(batch: TensorDictBase, *, episodes: int = EPISODES) -> None:
    """Each row: ``episodes`` episodes of HORIZON steps, each with one code, done at its end."""
    assert batch.shape[-1] == episodes * HORIZON
    done = batch["next", "done"].squeeze(-1)
    expected = torch.zeros_like(done)
    expected[..., HORIZON - 1 :: HORIZON] = True
    assert torch.equal(done, expected)
    for e in range(episodes):
        codes = batch["latent"][..., e * HORIZON : (e + 1) * HORIZON, :]
        assert torch.equal(codes, codes[..., :1, :].expand_as(codes))


def single_batch(seed: int, policy: torch.nn.Module) -> TensorDictBase:
    torch.manual_seed(seed)  # a worker seeds its global generator with its seed (action noise)
    collector = make_collector(
        "single",
        create_env_fn=circles_env,
        policy=policy,
        frames_per_batch=WORKER_FRAMES,
        seed=seed,
    )
    with closing_collector(collector):
        return next(iter(collector))


def child_pids() -> set[int]:
    """Live processes whose parent is this one (read from /proc: ray's raylet is not in mp)."""
    pids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == os.getpid() and fields[0] not in ("Z", "X"):
            pids.add(int(stat.parent.name))
    return pids


def new_children(before: set) -> set:
    return set(multiprocessing.active_children()) - before


def test_make_collector_rejects_what_breaks_whole_episodes() -> None:
    before = set(multiprocessing.active_children())
    policy = new_policy()
    build = functools.partial(make_collector, create_env_fn=circles_env, policy=policy)
    with pytest.raises(ValueError, match="unknown kind 'sync'"):
        build("sync", frames_per_batch=WORKER_FRAMES)
    with pytest.raises(ValueError, match="num_workers must be 1"):
        build("single", frames_per_batch=WORKER_FRAMES, num_workers=2)
    with pytest.raises(ValueError, match="num_workers must be >= 1"):
        build("multisync", frames_per_batch=WORKER_FRAMES, num_workers=0)
    # 2 workers x 48 frames: not whole episodes of 4 envs x 8 steps (32 frames)
    with pytest.raises(ValueError, match=r"share 48 frames.*\(32: env batch size x horizon\)"):
        build("multisync", frames_per_batch=96, num_workers=2)
    with pytest.raises(ValueError, match="use a multiple of 64"):
        build("ray", frames_per_batch=96, num_workers=2)
    with pytest.raises(ValueError, match="must split evenly across num_workers=3"):
        build("multisync", frames_per_batch=64, num_workers=3)
    with pytest.raises(ValueError, match=r"multiasync.*batch 48 frames"):
        build("multiasync", frames_per_batch=48, num_workers=2)
    # given explicitly, the episode size replaces the probe env
    with pytest.raises(ValueError, match=r"\(64: env batch size x horizon\)"):
        build("multisync", frames_per_batch=64, num_workers=2, episode_frames=64)
    with pytest.raises(TypeError, match=r"\['reset_at_each_iter'\] are set by make_collector"):
        build("single", frames_per_batch=WORKER_FRAMES, reset_at_each_iter=False)
    with pytest.raises(TypeError, match="returned int, expected a torchrl EnvBase"):
        make_collector("single", create_env_fn=lambda s: 0, policy=policy, frames_per_batch=8)
    assert new_children(before) == set()  # refused before any worker started
    assert COLLECTORS == ("single", "multisync", "multiasync", "ray")
    assert episode_batch_frames(circles_env(0)) == N_ENVS * HORIZON
    assert episode_batch_frames(CirclesEnv(batch_size=3, horizon=5)) == 15


def test_single_yields_whole_episodes_reproducibly() -> None:
    policy = new_policy()
    first, again = single_batch(SEED, policy), single_batch(SEED, policy)
    assert first.shape == (N_ENVS, EPISODES * HORIZON)
    assert_whole_episodes(first)
    assert (first.select(*KEYS) == again.select(*KEYS)).all()


@pytest.fixture(scope="module")
def multisync():
    """A two-worker MultiSyncCollector, its policy, iterator, first batch and the older children."""
    torch.set_num_threads(1)
    before = set(multiprocessing.active_children())
    policy = new_policy()
    collector = make_collector(
        "multisync",
        create_env_fn=circles_env,
        policy=policy,
        frames_per_batch=2 * WORKER_FRAMES,
        num_workers=2,
        seed=SEED,
    )
    try:
        iterator = iter(collector)
        yield collector, policy, iterator, next(iterator), before
    finally:
        collector.shutdown()


def test_multisync_concatenates_the_workers_single_batches(multisync) -> None:
    batch = multisync[3]
    assert batch.shape == (2 * N_ENVS, EPISODES * HORIZON)
    assert_whole_episodes(batch)
    # rows of worker i == the single collector's batch of an env built with seed + i
    policy = new_policy()
    for i in range(2):
        rows = batch[i * N_ENVS : (i + 1) * N_ENVS].select(*KEYS)
        assert (rows == single_batch(SEED + i, policy).select(*KEYS)).all()
    # the workers' envs draw different codes and different action noise
    assert not torch.equal(batch["latent"][:N_ENVS], batch["latent"][N_ENVS:])
    assert not torch.equal(batch["action"][:N_ENVS], batch["action"][N_ENVS:])


def test_multisync_same_seed_same_first_batch(multisync) -> None:
    batch = multisync[3]
    collector = make_collector(
        "multisync",
        create_env_fn=circles_env,
        policy=new_policy(),
        frames_per_batch=2 * WORKER_FRAMES,
        num_workers=2,
        seed=SEED,
    )
    with closing_collector(collector):
        again = next(iter(collector))
    assert (again.select(*KEYS) == batch.select(*KEYS)).all()


def test_multisync_update_policy_weights_reaches_every_worker(multisync) -> None:
    collector, policy, iterator = multisync[:3]
    set_loc_bias(policy, 7.0)
    stale = next(iterator)
    assert not (stale["loc"] == 7.0).any()
    collector.update_policy_weights_()
    fresh = next(iterator)
    assert (fresh["loc"] == 7.0).all()  # both workers' rows, every step
    assert_whole_episodes(fresh)


def test_multisync_shutdown_ends_the_workers(multisync) -> None:
    collector, before = multisync[0], multisync[4]
    assert len(new_children(before)) == 2
    collector.shutdown()
    assert new_children(before) == set()


def test_a_collector_left_open_does_not_hang_the_exit() -> None:
    # torchrl 0.14.1 alone: the interpreter's exit joins workers that wait for orders, forever
    script = textwrap.dedent(
        """
        import torch
        from torchrl.envs import TransformedEnv
        from infogail_trl.collectors import make_collector
        from infogail_trl.envs import CirclesEnv
        from infogail_trl.modules import make_policy
        from infogail_trl.transforms import LatentCode

        def make_env(seed):
            return TransformedEnv(CirclesEnv(batch_size=4, horizon=8), LatentCode(3, seed=seed))

        if __name__ == "__main__":
            torch.set_num_threads(1)
            policy = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
            collector = make_collector(
                "multisync", create_env_fn=make_env, policy=policy, frames_per_batch=64,
                num_workers=2,
            )
            print(next(iter(collector)).shape)
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "torch.Size([8, 8])" in done.stdout


def test_multiasync_yields_one_workers_whole_episodes() -> None:
    before = set(multiprocessing.active_children())
    policy = new_policy()
    collector = make_collector(
        "multiasync",
        create_env_fn=circles_env,
        policy=policy,
        frames_per_batch=WORKER_FRAMES,
        num_workers=2,
        seed=SEED,
    )
    with closing_collector(collector):
        iterator = iter(collector)
        batches = [next(iterator) for _ in range(2)]
        for batch in batches:
            assert batch.shape == (N_ENVS, EPISODES * HORIZON)
            assert_whole_episodes(batch)
        set_loc_bias(policy, 7.0)
        collector.update_policy_weights_()
        # Batches begun before the update predate it. Their number is not bounded by the worker
        # count: a worker whose put times out on the one-slot queue collects on (torchrl's
        # runner), so a loaded machine sees more of them. What must hold: the update arrives.
        later = []
        while len(later) < 12 and later[-2:] != [True, True]:
            later.append(bool((next(iterator)["loc"] == 7.0).all()))
        assert later[-2:] == [True, True], f"after the update, all-7 batches: {later}"
    assert new_children(before) == set()


def test_ray_collector_local_cluster(multisync, monkeypatch) -> None:
    ray = pytest.importorskip("ray")
    # torchrl's Ray weight sync waits 60 s (a module constant) for the workers to join its
    # process group; two workers importing torch on a loaded 2-core machine can take longer
    from torchrl.weight_update import _ray as ray_weight_sync

    monkeypatch.setattr(ray_weight_sync, "_DIST_TIMEOUT", datetime.timedelta(seconds=300))
    multisync_batch = multisync[3]
    children = child_pids()
    policy = new_policy()
    collector = make_collector(
        "ray",
        create_env_fn=circles_env,
        policy=policy,
        frames_per_batch=2 * WORKER_FRAMES,
        num_workers=2,
        seed=SEED,
        ray_init_config={
            "num_cpus": 2,
            "include_dashboard": False,
            "log_to_driver": False,
            "configure_logging": False,
            # the workers import this module's env factory (a package's would need nothing)
            "runtime_env": {"env_vars": {"PYTHONPATH": str(Path(__file__).parent)}},
        },
        remote_configs={"num_cpus": 1},
    )
    with closing_collector(collector):
        iterator = iter(collector)
        batch = next(iterator)
        assert batch.shape == (2 * N_ENVS, EPISODES * HORIZON)
        assert_whole_episodes(batch)
        # same seeds, same weights: the Ray workers collect what the local processes collect
        assert (batch.select(*KEYS) == multisync_batch.select(*KEYS)).all()
        set_loc_bias(policy, 7.0)
        collector.update_policy_weights_()
        assert (next(iterator)["loc"] == 7.0).all()
    assert not ray.is_initialized()  # the collector started Ray, so shutdown() stopped it
    deadline = time.monotonic() + 10
    while child_pids() - children and time.monotonic() < deadline:
        time.sleep(0.2)
    assert child_pids() - children == set()

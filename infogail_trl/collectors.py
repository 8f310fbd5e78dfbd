"""Collectors for InfoGAIL runs: torchrl's own collectors behind one factory, whole episodes only.

``make_collector(kind, ...)`` builds one of torchrl's collectors:

======================  ==========================================  =============================
``kind``                torchrl class                               one yielded batch
======================  ==========================================  =============================
``"single"``            :class:`~torchrl.collectors.Collector`      ``[n_envs, T]``
``"multisync"``         :class:`~torchrl.collectors.                ``[num_workers * n_envs, T]``
                        MultiSyncCollector`                         (workers' batches concatenated)
``"multiasync"``        :class:`~torchrl.collectors.                ``[n_envs, T]``: one worker's
                        MultiAsyncCollector`                        batch, first ready first served
``"ray"``               :class:`~torchrl.collectors.distributed.    ``[num_workers * n_envs, T]``
                        RayCollector` (``sync=True``)               (workers' batches concatenated)
======================  ==========================================  =============================

``n_envs`` is the batch size of one worker's env (``CirclesEnv(batch_size=n_envs)``) and the
time dim ``T`` is last, as in ``env.rollout``; rows ``i * n_envs ... (i + 1) * n_envs - 1`` of a
``multisync`` / ``ray`` batch come from worker ``i``. An unbatched env (``batch_size=[]``, e.g. a
``GymEnv``) gives ``[T]`` (single, multiasync) and ``[num_workers, T]`` (multisync, ray). Every
batch holds ``frames_per_batch`` frames, whatever the kind: multisync and ray split them evenly
across the workers, and each multiasync worker collects all of them for the batch it delivers.

Every batch starts with a reset (``reset_at_each_iter=True``) and holds whole episodes: a
worker's share of ``frames_per_batch`` must be a multiple of its env's episode batch (env batch
size times horizon, read from a probe env, or given as ``episode_frames``), so the ``LatentCode``
code is drawn at each episode's start and held through it, and GAE sees aligned episodes.

Worker ``i`` builds its env with ``create_env_fn(seed + i)`` (:class:`WorkerEnvFn`, picklable);
in its own process it first seeds torch's, numpy's and Python's global generators with
``seed + i`` (the policy's action noise). Same ``seed``: the same batches (multisync and ray
give the very same ones; multiasync's order of arrival varies); distinct workers: distinct envs,
codes and noise. ``"single"`` builds ``create_env_fn(seed)`` and samples actions from this
process's generator, which the caller seeds.

``update_policy_weights_()`` pushes the policy's current parameters to every worker (torchrl's
weight sync schemes: shared memory for the local processes, the Ray object store for Ray). The
local multi-process collectors move the policy's parameters into shared memory, so in-place
updates reach the workers even before the call; replaced tensors, a policy on another device and
Ray need it. A multiasync batch in flight at the call may come from the older weights.
``shutdown()`` ends the workers; ``closing_collector`` calls it on exit and on error, and a
collector left open is shut down when the interpreter exits (torchrl's workers would otherwise
keep it from exiting). With Ray, ``create_env_fn`` must be importable on the
workers (a function of an installed package, or defined in the driver's ``__main__``).
"""

from __future__ import annotations

import atexit
import random
import sys
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import (
    BaseCollector,
    Collector,
    MultiAsyncCollector,
    MultiSyncCollector,
)
from torchrl.envs import EnvBase, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType

__all__ = [
    "COLLECTORS",
    "WorkerEnvFn",
    "closing_collector",
    "episode_batch_frames",
    "make_collector",
]

COLLECTORS = ("single", "multisync", "multiasync", "ray")

# Set by make_collector itself: these define the batch layout the trainer relies on.
_RESERVED_KWARGS = ("reset_at_each_iter", "cat_results", "sync", "num_collectors", "create_env_fn")


class WorkerEnvFn:
    """The picklable env factory of one worker: ``create_env_fn(seed)``, global RNGs seeded first.

    Called in the worker's process (torchrl calls it with no argument), it seeds torch's, numpy's
    and Python's global generators with ``seed`` (``seed_global=True``), then returns
    ``create_env_fn(seed)``: the env and its ``LatentCode`` take their seeds from the factory
    (``TransformedEnv.set_seed`` seeds the base env only), the policy's samples from the global
    generator.

    Example:
        >>> import torch
        >>> from infogail_trl.collectors import WorkerEnvFn
        >>> from infogail_trl.envs import CirclesEnv
        >>> env = WorkerEnvFn(lambda seed: CirclesEnv(seed=seed), 3)()  # in a worker process
        >>> noise = torch.rand(2)
        >>> _ = torch.manual_seed(3)
        >>> torch.equal(noise, torch.rand(2))
        True
    """

    def __init__(
        self, create_env_fn: Callable[[int], EnvBase], seed: int, *, seed_global: bool = True
    ) -> None:
        if not callable(create_env_fn):
            raise TypeError(f"WorkerEnvFn: create_env_fn must be callable, got {create_env_fn!r}")
        self.create_env_fn = create_env_fn
        self.seed = int(seed)
        self.seed_global = bool(seed_global)

    def __call__(self, **kwargs: Any) -> EnvBase:
        if self.seed_global:
            torch.manual_seed(self.seed)
            np.random.seed(self.seed % 2**32)
            random.seed(self.seed)
        env = self.create_env_fn(self.seed, **kwargs)
        if not isinstance(env, EnvBase):
            raise TypeError(
                f"WorkerEnvFn: create_env_fn({self.seed}) returned {type(env).__name__}, "
                "expected a torchrl EnvBase"
            )
        return env

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.create_env_fn!r}, seed={self.seed})"


def _horizon(env: EnvBase) -> int | None:
    """Steps of one episode if the env fixes them: a ``horizon`` attribute or a ``StepCounter``."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    horizon = getattr(base, "horizon", None)
    if isinstance(horizon, int) and horizon > 0:
        return horizon
    if isinstance(env, TransformedEnv):
        for t in env.transform:
            if isinstance(t, StepCounter) and t.max_steps is not None:
                return int(t.max_steps)
    return None


def episode_batch_frames(env: EnvBase) -> int | None:
    """Frames of one batch of episodes of ``env``: env batch size times horizon (``None``: unknown).

    The horizon is the base env's ``horizon`` attribute (``CirclesEnv``) or the ``max_steps`` of a
    ``StepCounter`` transform; envs whose episodes can end early (a crash) have none.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from infogail_trl.collectors import episode_batch_frames
        >>> from infogail_trl.envs import CirclesEnv
        >>> from infogail_trl.transforms import LatentCode
        >>> env = TransformedEnv(CirclesEnv(batch_size=32, horizon=128), LatentCode(3))
        >>> episode_batch_frames(env)
        4096
    """
    horizon = _horizon(env)
    return None if horizon is None else env.batch_size.numel() * horizon


class _MergeWorkers:
    """multisync/ray postproc: ``[workers, n_envs, T]`` -> ``[workers * n_envs, T]`` on ``device``.

    A stack of unbatched envs' ``[workers, T]`` batches is kept as it is.
    """

    def __init__(self, *, device: torch.device | None = None, postproc: Callable | None = None):
        self.device = device
        self.postproc = postproc

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if batch.ndim >= 3:
            batch = batch.flatten(0, 1)
        if self.device is not None:
            batch = batch.to(self.device)
        return self.postproc(batch) if self.postproc is not None else batch


def _check_frames(
    kind: str,
    *,
    frames_per_batch: int,
    num_workers: int,
    env_batch: int | None,
    frames_per_episode: int | None,
) -> int:
    """A worker's share of ``frames_per_batch``, checked to hold whole episodes of its env."""
    if frames_per_batch < 1:
        raise ValueError(f"make_collector: frames_per_batch must be >= 1, got {frames_per_batch}")
    splits = num_workers if kind in ("multisync", "ray") else 1
    if frames_per_batch % splits:
        raise ValueError(
            f"make_collector({kind!r}): frames_per_batch={frames_per_batch} must split evenly "
            f"across num_workers={num_workers}"
        )
    share = frames_per_batch // splits
    where = f"each of the {num_workers} workers' share" if splits > 1 else "a worker's batch"
    if frames_per_episode is not None and share % frames_per_episode:
        raise ValueError(
            f"make_collector({kind!r}): frames_per_batch={frames_per_batch} gives {where} "
            f"{share} frames, not a multiple of the frames of one episode batch of its env "
            f"({frames_per_episode}: env batch size x horizon); batches must hold whole "
            f"episodes (the latent code is held per episode): use a multiple of "
            f"{splits * frames_per_episode}"
        )
    if env_batch is not None and share % env_batch:
        raise ValueError(
            f"make_collector({kind!r}): frames_per_batch={frames_per_batch} gives {where} "
            f"{share} frames, not a multiple of its env batch size {env_batch}"
        )
    return share


def make_collector(
    kind: str,
    *,
    create_env_fn: Callable[[int], EnvBase],
    policy: TensorDictModuleBase,
    frames_per_batch: int,
    num_workers: int = 1,
    seed: int = 0,
    device: torch.device | str | None = None,
    env_device: torch.device | str | None = None,
    ray_init_config: dict | None = None,
    episode_frames: int | None = None,
    **kwargs: Any,
) -> BaseCollector:
    """A torchrl collector of ``kind`` (one of :data:`COLLECTORS`) yielding whole episodes.

    Args:
        kind: ``"single"`` (in-process ``Collector``), ``"multisync"`` (``MultiSyncCollector``),
            ``"multiasync"`` (``MultiAsyncCollector``) or ``"ray"`` (``RayCollector``, needs
            the ``distributed`` extra: ``pip install -e ".[distributed]"``).
        create_env_fn: picklable ``create_env_fn(seed) -> EnvBase`` returning one worker's env
            with its ``LatentCode``, both seeded from ``seed``; worker ``i`` gets ``seed + i``.
        policy: the policy module; its parameters are sent to the workers.
        frames_per_batch: frames of each yielded batch (see the module docstring for the
            layout); a worker's share must be a multiple of its env's episode batch.
        num_workers: worker processes (Ray actors); 1 for ``"single"``.
        seed: the run seed.
        device: device of the policy and of the yielded batches (``None``: where they are).
        env_device: device of the envs (``None``: the env's own).
        ray_init_config: ``ray.init`` keyword arguments for ``"ray"`` (``None``: torchrl's
            default, which joins the cluster of ``RAY_ADDRESS`` or starts a local one), e.g.
            ``{"address": "auto"}`` or ``{"address": "ray://head:10001"}``.
        episode_frames: frames of one episode batch of a worker's env (env batch x horizon);
            ``None`` reads it from a probe env ``create_env_fn(seed)`` built here (see
            :func:`episode_batch_frames`; unknown for envs without a fixed horizon).
        **kwargs: passed on to the torchrl class, e.g. ``exploration_type`` (default
            ``ExplorationType.RANDOM``, as the trainer collects), ``postproc``,
            ``num_sub_threads``; for ``"ray"`` also ``remote_configs`` and ``collector_kwargs``.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from infogail_trl.collectors import closing_collector, make_collector
        >>> from infogail_trl.envs import CirclesEnv
        >>> from infogail_trl.modules import make_policy
        >>> from infogail_trl.transforms import LatentCode
        >>> def make_env(seed):
        ...     return TransformedEnv(
        ...         CirclesEnv(batch_size=4, horizon=8, seed=seed), LatentCode(3, seed=seed)
        ...     )
        >>> policy = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
        >>> with closing_collector(
        ...     make_collector("single", create_env_fn=make_env, policy=policy, frames_per_batch=64)
        ... ) as collector:
        ...     batch = next(iter(collector))
        >>> batch.shape  # [n_envs, T]: two episodes of 8 steps per env
        torch.Size([4, 16])
        >>> codes = batch["latent"]
        >>> bool((codes[:, :8] == codes[:, :1]).all() and (codes[:, 8:] == codes[:, 8:9]).all())
        True

        With processes (``if __name__ == "__main__":`` guard in scripts),
        ``make_collector("multisync", ..., frames_per_batch=128, num_workers=2)`` yields
        ``[8, 16]``: worker 0's four envs, then worker 1's.
    """
    if kind not in COLLECTORS:
        raise ValueError(f"make_collector: unknown kind {kind!r}; expected one of {COLLECTORS}")
    reserved = sorted(set(kwargs) & set(_RESERVED_KWARGS))
    if reserved:
        raise TypeError(
            f"make_collector: {reserved} are set by make_collector (whole episodes, "
            f"[envs, T] batches) and cannot be passed"
        )
    num_workers = int(num_workers)
    if num_workers < 1:
        raise ValueError(f"make_collector: num_workers must be >= 1, got {num_workers}")
    if kind == "single" and num_workers != 1:
        raise ValueError(
            f"make_collector('single'): num_workers must be 1, got {num_workers}; use "
            "'multisync', 'multiasync' or 'ray' for several workers"
        )
    if not callable(create_env_fn):
        raise TypeError(f"make_collector: create_env_fn must be callable, got {create_env_fn!r}")
    seed = int(seed)
    device = torch.device(device) if device is not None else None
    env_device = torch.device(env_device) if env_device is not None else None

    env = None
    env_batch = None
    if kind == "single" or episode_frames is None:
        env = create_env_fn(seed)
        if not isinstance(env, EnvBase):
            raise TypeError(
                f"make_collector: create_env_fn({seed}) returned {type(env).__name__}, "
                "expected a torchrl EnvBase"
            )
        env_batch = env.batch_size.numel()
        if episode_frames is None:
            episode_frames = episode_batch_frames(env)
    frames_per_batch = int(frames_per_batch)
    try:
        share = _check_frames(
            kind,
            frames_per_batch=frames_per_batch,
            num_workers=num_workers,
            env_batch=env_batch,
            frames_per_episode=episode_frames,
        )
    except ValueError:
        if env is not None:
            env.close()
        raise
    if env is not None and kind != "single":
        env.close()  # the probe: workers build their own

    options: dict[str, Any] = {
        "exploration_type": ExplorationType.RANDOM,
        "auto_register_policy_transforms": False,
    }
    options.update(kwargs)
    total_frames = options.pop("total_frames", -1)
    if kind == "single":
        return Collector(
            env,
            policy,
            frames_per_batch=share,
            total_frames=total_frames,
            reset_at_each_iter=True,
            policy_device=device,
            storing_device=device,
            env_device=env_device,
            **options,
        )
    env_fns = [WorkerEnvFn(create_env_fn, seed + i) for i in range(num_workers)]
    if kind in ("multisync", "multiasync"):
        cls = MultiSyncCollector if kind == "multisync" else MultiAsyncCollector
        if kind == "multisync":
            options["cat_results"] = "stack"
            options["postproc"] = _MergeWorkers(postproc=options.get("postproc"))
        collector = cls(
            env_fns,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            reset_at_each_iter=True,
            policy_device=device,
            storing_device=device,
            env_device=env_device,
            **options,
        )
    else:
        collector = _make_ray_collector(
            env_fns,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            device=device,
            env_device=env_device,
            ray_init_config=ray_init_config,
            options=options,
        )
    # Registered after multiprocessing's own exit hook, so it runs before it (see below).
    atexit.register(_shutdown_at_exit, weakref.ref(collector))
    return collector


def _shutdown_at_exit(ref: weakref.ref) -> None:
    """Shut down a collector still alive when the interpreter exits (torchrl 0.14.1 hangs there).

    Without it, the interpreter's exit joins workers that wait for orders; and even after
    ``shutdown()``, the weight sync schemes that the multi-process collectors keep (and do not
    shut down) start a queue thread from ``__del__`` during finalization, which never returns.
    """
    collector = ref()
    if collector is None:
        return
    try:
        collector.shutdown()
    except Exception:  # exiting anyway: a worker already gone is no error here
        pass
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        try:
            scheme.shutdown()
        except Exception:
            pass


def _make_ray_collector(
    env_fns: list[WorkerEnvFn],
    policy: TensorDictModuleBase,
    *,
    frames_per_batch: int,
    total_frames: int,
    device: torch.device | None,
    env_device: torch.device | None,
    ray_init_config: dict | None,
    options: dict[str, Any],
) -> BaseCollector:
    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise ImportError(
            "make_collector('ray') needs the ray package: pip install -e '.[distributed]'"
        ) from err
    from torchrl.collectors.distributed import RayCollector

    collector_kwargs = dict(options.pop("collector_kwargs", None) or {})
    collector_kwargs.setdefault(
        "auto_register_policy_transforms", options.pop("auto_register_policy_transforms")
    )
    if ray_init_config is not None:
        ray_init_config = dict(ray_init_config)
    collector = RayCollector(
        env_fns,
        policy,
        frames_per_batch=frames_per_batch,
        # torchrl 0.14.1's RayCollector stops at once on total_frames=-1 (endless elsewhere)
        total_frames=sys.maxsize if total_frames is None or total_frames < 0 else total_frames,
        reset_at_each_iter=True,
        sync=True,
        collector_class=Collector,
        collector_kwargs=collector_kwargs,
        # the workers' batches come back to this process on CPU, then move to ``device``
        policy_device=device,
        storing_device=torch.device("cpu"),
        env_device=env_device,
        postproc=_MergeWorkers(device=device, postproc=options.pop("postproc", None)),
        ray_init_config=ray_init_config,
        **options,
    )
    try:
        # first sync of the weights: the workers collect with the policy's current parameters
        collector.update_policy_weights_()
    except Exception:
        collector.shutdown()
        raise
    return collector


@contextmanager
def closing_collector(collector: BaseCollector) -> Iterator[BaseCollector]:
    """``with closing_collector(make_collector(...)) as c:``: ``c.shutdown()`` on exit and on error.

    Example:
        >>> from infogail_trl.collectors import closing_collector
        >>> from infogail_trl.envs import CirclesEnv
        >>> from torchrl.collectors import Collector
        >>> with closing_collector(Collector(CirclesEnv(), None, frames_per_batch=8)) as c:
        ...     next(iter(c)).shape
        torch.Size([1, 8])
    """
    try:
        yield collector
    finally:
        collector.shutdown()

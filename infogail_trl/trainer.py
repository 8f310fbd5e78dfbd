"""``InfoGAILTrainer``: collector + replay buffers + losses + optimisers, one iteration at a time.

The iteration (DESIGN.md; paper, Algorithm 2), each step a method of its own:

    batch = trainer.collect()                  # codes drawn at reset, held per episode
    trainer.extend_generated(batch)            # generated-sample replay buffer (or this batch)
    trainer.update_critic()                    # n_critic steps, WGAN: RMSprop + weight clipping
    trainer.update_posterior()                 # n_post steps, Adam on -log Q(c|s,a)
    trainer.compute_rewards(batch)             # -D + lambda1 log Q (+ lambda0 env reward)
    trainer.update_policy(batch)               # GAE(V(s,c)), then TRPO (or PPO); value step

GAIL is the same trainer with ``lambda_info=0``; BC is :meth:`pretrain_bc` alone.

Devices: ``device`` (``TrainerConfig.device``: ``auto|cpu|cuda[:N]``) holds the networks, the
losses, the samples of both buffers and the collected batch (GAE and the policy step run there).
Buffers store exactly the keys that D, Q and the BC step read (modules' ``in_keys``, nested keys
included), in memory on the device or memory-mapped on disk (``buffer_storage="memmap"``).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.collectors import BaseCollector, Collector
from torchrl.data import ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers.storages import TensorStorage
from torchrl.envs import Compose, EnvBase
from torchrl.envs.utils import ExplorationType
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from infogail_trl._atomic import atomic_write
from infogail_trl._device import resolve_device
from infogail_trl.data.buffer import STORAGES, bytes_per_frame, make_storage, stored_data
from infogail_trl.modules.posterior import Posterior
from infogail_trl.objectives.bc import bc_pretrain
from infogail_trl.objectives.critic_loss import CriticLoss, check_reward_pair
from infogail_trl.objectives.posterior_loss import PosteriorLoss
from infogail_trl.objectives.trpo import TRPOLoss, trpo_step
from infogail_trl.transforms.critic_reward import CriticReward
from infogail_trl.transforms.latent_code import LatentCode
from infogail_trl.transforms.posterior_reward import PosteriorReward
from infogail_trl.transforms.reward_augmentation import RewardAugmentation

__all__ = [
    "HOOKS",
    "InfoGAILTrainer",
    "POLICY_OPTIMIZERS",
    "TERMINATIONS",
    "TrainerConfig",
    "resolve_device",
]

logger = logging.getLogger(__name__)

POLICY_OPTIMIZERS = ("trpo", "ppo")
# hook name -> what the hook is called with
HOOKS = {
    "after_collect": "(trainer, batch): may inspect or edit the batch before any update",
    "after_rewards": "(trainer, batch): the rewards the policy step will see are written",
    "after_iteration": "(trainer, stats): the iteration's statistics, before they are logged",
}
TERMINATIONS = ("forbid", "survival_offset")
TERMINATION_HELP = (
    "Why: where episodes can end early (a crash, leaving the road), the imitation reward decides "
    "whether ending is worth it. -D(s, a) and lambda1 * log Q(c|s, a) are mostly negative, so a "
    "policy that crashes at once collects less of that negative reward than one that keeps "
    "driving, and learns to crash. Choose trainer.termination=survival_offset with "
    "trainer.critic_reward_offset > 0 (a constant paid for every step alive, as the authors' "
    "code does: r = 2 + 0.1 D + log Q on pass) large enough that the per-step reward stays "
    "positive."
)


@dataclass
class TrainerConfig:
    """Hyperparameters of :class:`InfoGAILTrainer` (defaults: the circles task).

    :func:`~infogail_trl.experiment.trainer_config` builds one from a composed config's
    ``trainer`` section; an unknown option there is an error that names it.

    Example:
        >>> config = TrainerConfig(iterations=10, critic_loss="wgan")
        >>> config.reward_convention(), config.replay_buffer
        ('wgan', True)
        >>> TrainerConfig(policy_optimizer="sgd").validate()
        Traceback (most recent call last):
        ...
        ValueError: TrainerConfig: unknown policy_optimizer 'sgd'; expected one of ('trpo', 'ppo')
    """

    seed: int = 0
    iterations: int = 100
    frames_per_batch: int = 4096
    # generated-sample replay buffer ("RB"); False = InfoGAIL\RB (sample the current batch only)
    replay_buffer: bool = True
    replay_buffer_size: int = 16384
    # critic D
    critic_loss: str = "wgan"
    critic_lr: float = 5e-5
    critic_clip: float = 0.01
    critic_gp_coef: float = 10.0
    critic_steps: int = 10
    critic_warmup_steps: int = 0  # extra steps at iteration 0, decreasing linearly to 0
    critic_warmup_iterations: int = 0
    critic_batch_size: int = 512
    # posterior Q
    posterior_lr: float = 1e-4
    posterior_steps: int = 50
    posterior_batch_size: int = 512
    # reward = scale * r(D) + offset + lambda_info log Q + lambda_env env_reward
    lambda_info: float = 1.0
    lambda_env: float = 0.0
    critic_reward: str = "auto"  # auto (wgan -> -D, gan -> -log D) | wgan | gan | gan_logit
    critic_reward_scale: float = 1.0
    critic_reward_offset: float = 0.0
    normalize_critic_reward: bool = False
    # policy optimisation
    policy_optimizer: str = "trpo"
    gamma: float = 0.95
    gae_lambda: float = 0.97
    max_kl: float = 0.01
    cg_damping: float = 0.1
    cg_iters: int = 10
    line_search_steps: int = 10
    line_search_ratio: float = 0.8
    # Fisher-vector products on every k-th sample (1: the whole batch, as the authors)
    fisher_stride: int = 1
    ppo_clip: float = 0.2
    ppo_epochs: int = 10
    ppo_minibatch: int = 512
    ppo_lr: float = 3e-4
    entropy_coef: float = 0.0
    value_lr: float = 1e-3
    value_epochs: int = 5
    value_minibatch: int = 512
    # behaviour cloning pretraining
    bc_epochs: int = 50
    bc_lr: float = 1e-3
    bc_batch_size: int = 512
    # bookkeeping
    eval_every: int = 10
    checkpoint_every: int = 10
    progress_bar: bool = True
    # where networks, losses and samples live: auto (cuda if available, else cpu) | cpu | cuda[:N]
    device: str = "auto"
    # replay-buffer storage: memory (on the device) | memmap (files under run_dir or a temp dir)
    buffer_storage: str = "memory"
    # episodes that end early (crash, off-road): "forbid" (the task's episodes only end at the
    # horizon; a terminated step is an error) | "survival_offset" (critic_reward_offset > 0 pays
    # every step alive, the authors' constant; see TERMINATION_HELP)
    termination: str = "forbid"

    def reward_convention(self) -> str:
        """The :func:`~infogail_trl.transforms.critic_reward` convention of this config."""
        if self.critic_reward != "auto":
            return self.critic_reward
        return "gan" if self.critic_loss == "gan" else "wgan"

    def validate(self) -> None:
        if self.policy_optimizer not in POLICY_OPTIMIZERS:
            raise ValueError(
                f"TrainerConfig: unknown policy_optimizer {self.policy_optimizer!r}; "
                f"expected one of {POLICY_OPTIMIZERS}"
            )
        for name in ("frames_per_batch", "critic_batch_size", "posterior_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainerConfig: {name} must be >= 1, got {getattr(self, name)}")
        if self.lambda_info < 0:
            raise ValueError(f"TrainerConfig: lambda_info must be >= 0, got {self.lambda_info}")
        check_reward_pair(self.critic_loss, self.reward_convention())
        if self.termination not in TERMINATIONS:
            raise ValueError(
                f"TrainerConfig: unknown termination {self.termination!r}; expected one of "
                f"{TERMINATIONS}"
            )
        if self.termination == "survival_offset" and self.critic_reward_offset <= 0:
            raise ValueError(
                "TrainerConfig: termination='survival_offset' needs critic_reward_offset > 0, "
                f"got {self.critic_reward_offset}. " + TERMINATION_HELP
            )
        if self.buffer_storage not in STORAGES:
            raise ValueError(
                f"TrainerConfig: unknown buffer_storage {self.buffer_storage!r}; "
                f"expected one of {STORAGES}"
            )


def _timed(step: str) -> Callable:
    """Adds a method's wall time to ``self.step_times[step]`` (reported as ``time/<step>``)."""

    def wrap(method: Callable) -> Callable:
        @functools.wraps(method)
        def timed(self: InfoGAILTrainer, *args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return method(self, *args, **kwargs)
            finally:
                self.step_times[step] = time.perf_counter() - start

        return timed

    return wrap


class InfoGAILTrainer:
    """Trains pi(a|s,c) against expert demonstrations with InfoGAIL (or GAIL with lambda_info=0).

    Args:
        env: the batched ``TransformedEnv`` the collector steps (it must contain ``latent``); with
            a ``collector`` given, a template env of the same specs (its spec gives the buffers'
            keys and sizes).
        latent: the env's :class:`LatentCode` transform.
        policy, value, critic, posterior: the four networks (see :mod:`infogail_trl.modules`).
        expert: expert (s, a) pairs, flat or ``[episodes, T]``, as a TensorDict or a torchrl
            ``ReplayBuffer`` (e.g. :func:`~infogail_trl.data.demo_replay_buffer`, memmap or not);
            ``mode`` is never read.
        config: the hyperparameters.
        logger: a torchrl logger (``log_scalar(name, value, step)``) or None.
        run_dir: where checkpoints go (None: no checkpoints).
        evaluate_fn: ``evaluate_fn(trainer) -> dict`` called every ``eval_every`` iterations.
        collector: a torchrl collector (e.g. from ``infogail_trl.collectors.make_collector``)
            giving batches of whole episodes ``[n_envs, T]``; None: a single-process
            ``Collector`` on ``env``. Its ``update_policy_weights_()`` is called after every
            policy change and its ``shutdown()`` by :meth:`close` (the trainer is a context
            manager, and :meth:`train` closes it on error).
        can_terminate: whether the task's episodes can end before the horizon (crash, off-road);
            then ``config.termination`` must say how the reward handles it (not ``"forbid"``).
        device: where networks, losses and samples live (None: ``config.device``).
        rollout_metrics: ``fn(batch) -> {name: float}`` on each collected batch (e.g. a task's
            :meth:`~infogail_trl.tasks.Task.rollout_metrics`: distance driven), logged as
            ``rollout/<name>`` every iteration: a learning curve without extra rollouts.

    Exact resume (:meth:`load_checkpoint`) holds with the default single-process collector; the
    RNG states of a multi-process collector's workers are not in the checkpoint.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from infogail_trl.envs import CirclesEnv
        >>> from infogail_trl.experts import collect_circles_demos
        >>> from infogail_trl.modules import make_critic, make_policy, make_posterior, make_value
        >>> from infogail_trl.trainer import InfoGAILTrainer, TrainerConfig
        >>> from infogail_trl.transforms import LatentCode
        >>> latent = LatentCode(3)
        >>> nets = dict(
        ...     policy=make_policy(observation_dim=10, action_dim=2, latent_dim=3, hidden=(8,)),
        ...     value=make_value(observation_dim=10, latent_dim=3, hidden=(8,)),
        ...     critic=make_critic(observation_dim=10, action_dim=2, hidden=(8,)),
        ...     posterior=make_posterior(observation_dim=10, action_dim=2, latent_dim=3,
        ...                              hidden=(8,)))
        >>> config = TrainerConfig(frames_per_batch=32, critic_steps=1, posterior_steps=1,
        ...                        device="cpu", progress_bar=False)
        >>> with InfoGAILTrainer(
        ...     env=TransformedEnv(CirclesEnv(batch_size=4, horizon=8), latent), latent=latent,
        ...     expert=collect_circles_demos(episodes_per_mode=1, horizon=8), config=config,
        ...     **nets,
        ... ) as trainer:
        ...     stats = trainer.train_iteration()
        >>> trainer.generated_keys, trainer.buffer_bytes_per_frame["generated"]  # 40 + 8 + 12
        (['observation', 'action', 'latent'], 60)
    """

    def __init__(
        self,
        *,
        env: EnvBase,
        latent: LatentCode,
        policy: ProbabilisticActor,
        value: TensorDictModuleBase,
        critic: TensorDictModuleBase,
        posterior: Posterior,
        expert: TensorDictBase | ReplayBuffer,
        config: TrainerConfig,
        logger: Any = None,
        run_dir: str | os.PathLike | None = None,
        evaluate_fn: Callable[[InfoGAILTrainer], dict] | None = None,
        collector: BaseCollector | None = None,
        device: torch.device | str | None = None,
        can_terminate: bool = False,
        rollout_metrics: Callable[[TensorDictBase], dict[str, float]] | None = None,
    ) -> None:
        config.validate()
        if can_terminate and config.termination == "forbid":
            raise ValueError(
                "InfoGAILTrainer: this task's episodes can terminate early, and "
                "trainer.termination='forbid'. " + TERMINATION_HELP
            )
        self.config = config
        self.device = resolve_device(config.device if device is None else device)
        self.latent = latent
        self.policy = policy.to(self.device)
        self.value = value.to(self.device)
        self.critic = critic.to(self.device)
        self.posterior = posterior.to(self.device)
        self.logger = logger
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.evaluate_fn = evaluate_fn
        self.rollout_metrics = rollout_metrics
        self.iteration = 0
        self.frames = 0
        #: ``time.perf_counter()`` the run's clock counts from (this construction, unless the
        #: caller sets an earlier start, e.g. before loading demos)
        self.clock_start = time.perf_counter()
        #: wall seconds of the run before this process, carried by a resumed checkpoint
        self.wall_time_carried_s = 0.0
        #: wall seconds of each step of the last iteration (collect, critic, posterior, ...)
        self.step_times: dict[str, float] = {}
        self._closed = False
        self._hooks: dict[str, list[Callable[..., Any]]] = {name: [] for name in HOOKS}
        self.history: list[dict[str, float]] = []
        torch.manual_seed(config.seed)
        latent.manual_seed(config.seed)

        self.env = env
        if collector is None:
            self.env.set_seed(config.seed)
        self.generated_keys = self._generated_keys()
        self.expert_keys = self._expert_keys()
        self._check_generated_keys()
        self._check_expert(stored_data(expert) if isinstance(expert, ReplayBuffer) else expert)
        if collector is None:
            collector = Collector(
                self.env,
                policy,
                frames_per_batch=config.frames_per_batch,
                total_frames=-1,
                reset_at_each_iter=True,
                auto_register_policy_transforms=False,
                exploration_type=ExplorationType.RANDOM,
                env_device=self.env.device,
                policy_device=self.device,
                storing_device=self.device,
            )
        self.collector = collector
        self._collector_iter = None

        self.expert_buffer, self.expert_data = self._make_expert_buffer(expert)
        capacity = config.replay_buffer_size if config.replay_buffer else config.frames_per_batch
        self.generated_buffer = TensorDictReplayBuffer(
            storage=self._storage(max(capacity, config.frames_per_batch), "generated"),
            batch_size=config.critic_batch_size,
        )
        self._log_buffers()

        self.critic_loss = CriticLoss(
            self.critic,
            loss_type=config.critic_loss,
            clip_value=config.critic_clip,
            gp_coef=config.critic_gp_coef,
        ).to(self.device)
        self.posterior_loss = PosteriorLoss(self.posterior).to(self.device)
        if config.critic_loss == "wgan":
            self.critic_optim = torch.optim.RMSprop(critic.parameters(), lr=config.critic_lr)
        else:
            self.critic_optim = torch.optim.Adam(
                critic.parameters(), lr=config.critic_lr, betas=(0.5, 0.9)
            )
        self.posterior_optim = torch.optim.Adam(posterior.parameters(), lr=config.posterior_lr)

        self.critic_reward = CriticReward(
            critic,
            convention=config.reward_convention(),
            scale=config.critic_reward_scale,
            offset=config.critic_reward_offset,
            normalize=config.normalize_critic_reward,
        )
        self.posterior_reward = PosteriorReward(posterior, coef=config.lambda_info)
        self.reward_augmentation = RewardAugmentation(coef=config.lambda_env)
        self.gae = GAE(
            gamma=config.gamma, lmbda=config.gae_lambda, value_network=value, average_gae=False
        ).to(self.device)
        if config.policy_optimizer == "trpo":
            self.trpo_loss = TRPOLoss(policy, entropy_coeff=config.entropy_coef).to(self.device)
            self.value_optim = torch.optim.Adam(value.parameters(), lr=config.value_lr)
            self.ppo_loss = None
        else:
            self.ppo_loss = ClipPPOLoss(
                policy,
                value,
                clip_epsilon=config.ppo_clip,
                entropy_bonus=config.entropy_coef > 0,
                entropy_coeff=config.entropy_coef,
                normalize_advantage=True,
                loss_critic_type="l2",
            ).to(self.device)
            self.ppo_optim = torch.optim.Adam(self.ppo_loss.parameters(), lr=config.ppo_lr)

    # ------------------------------------------------------------------ buffers
    def _generated_keys(self) -> list[NestedKey]:
        """What D and Q read from generated pairs (their ``in_keys`` and the code Q scores)."""
        latent_key = getattr(self.posterior, "latent_key", self.latent.out_key)
        return _unique([*self.critic.in_keys, *self.posterior.in_keys, latent_key])

    def _expert_keys(self) -> list[NestedKey]:
        """What D reads from expert pairs, plus what BC reads (policy state inputs, action)."""
        state = [k for k in self.policy.in_keys if k != self.latent.out_key]
        return _unique([*self.critic.in_keys, *state, self.env.action_key])

    def _storage(self, size: int, name: str) -> TensorStorage:
        """A storage per ``config.buffer_storage``: on the device, or memmap files on disk."""
        if self.config.buffer_storage == "memmap":
            root = None
            if self.run_dir is not None:
                root = self.run_dir / "buffers"
                root.mkdir(parents=True, exist_ok=True)
            # a fresh folder per buffer: two trainers in one run folder never share files
            scratch_dir = tempfile.mkdtemp(prefix=f"{name}-", dir=root)
            return make_storage(size, storage="memmap", scratch_dir=scratch_dir)
        return make_storage(size, storage="memory", device=self.device)

    def _make_expert_buffer(
        self, expert: TensorDictBase | ReplayBuffer
    ) -> tuple[ReplayBuffer, TensorDictBase]:
        if isinstance(expert, ReplayBuffer):
            # Used as given (copying a memmap demo set would defeat it); samples are narrowed to
            # the keys read before they reach the device.
            return expert, stored_data(expert)
        expert = expert.reshape(-1) if expert.ndim != 1 else expert
        data = expert.select(*self.expert_keys)
        buffer = TensorDictReplayBuffer(
            storage=self._storage(data.shape[0], "expert"),
            batch_size=self.config.critic_batch_size,
        )
        buffer.extend(data)
        return buffer, stored_data(buffer)

    @property
    def buffer_bytes_per_frame(self) -> dict[str, int]:
        """Bytes one frame takes in each buffer: ``{"generated": ..., "expert": ...}``."""
        # (keys that the policy writes, not the env, are not in the template and not counted)
        template = self.env.fake_tensordict().select(*self.generated_keys, strict=False)
        return {
            "generated": bytes_per_frame(template),
            "expert": bytes_per_frame(self.expert_data[:1]),
        }

    def _log_buffers(self) -> None:
        sizes = self.buffer_bytes_per_frame
        gen_cap = self.generated_buffer.storage.max_size
        extra = sorted(
            map(str, set(self.expert_data.keys(True, True)) - set(map(_key, self.expert_keys)))
        )
        note = ""
        if extra:
            note = f" (it also stores unread keys {extra}: demo_replay_buffer(keys=...) omits them)"
        where = self.config.buffer_storage
        if where == "memory":
            where = f"memory on {self.device}"
        logger.info(
            "InfoGAILTrainer: buffers (%s): generated %s = %d B/frame x %d frames = %.1f MB; "
            "expert %s = %d B/frame x %d frames%s",
            where,
            [str(k) for k in self.generated_keys],
            sizes["generated"],
            gen_cap,
            sizes["generated"] * gen_cap / 1e6,
            [str(k) for k in self.expert_keys],
            sizes["expert"],
            len(self.expert_buffer),
            note,
        )

    def _sample(self, buffer: ReplayBuffer, keys: Sequence[NestedKey], n: int) -> TensorDictBase:
        return buffer.sample(n).select(*keys).to(self.device)

    def register_hook(self, name: str, fn: Callable[..., Any]) -> None:
        """Call ``fn`` at point ``name`` of every iteration (see :data:`HOOKS`)."""
        if name not in HOOKS:
            raise ValueError(f"register_hook: unknown hook {name!r}; expected one of {list(HOOKS)}")
        self._hooks[name].append(fn)

    def _run_hooks(self, name: str, *args: Any) -> None:
        for fn in self._hooks[name]:
            fn(self, *args)

    # ------------------------------------------------------------------ the iteration, step by step
    def _check_generated_keys(self) -> None:
        have = set(self.env.fake_tensordict().keys(True, True)) | set(self.policy.out_keys)
        for name, module in (("critic", self.critic), ("posterior", self.posterior)):
            missing = [k for k in module.in_keys if _key(k) not in have]
            if missing:
                raise KeyError(
                    f"InfoGAILTrainer: the {name} reads {missing}, which the env does not "
                    f"write (its keys: {sorted(map(str, have))})"
                )

    def _check_expert(self, expert: TensorDictBase) -> None:
        have = expert.keys(True)
        for name, keys in (("the critic", self.critic.in_keys), ("BC", self.expert_keys)):
            needed = [k for k in keys if k not in have]
            if needed:
                raise KeyError(
                    f"InfoGAILTrainer: the expert data lacks {needed} needed by {name} "
                    f"(it has {sorted(map(str, expert.keys(True, True)))})"
                )
        spec = self.env.full_observation_spec
        for key in self.critic.in_keys:
            if key in spec.keys(True) and expert.get(key).shape[-1] != spec[key].shape[-1]:
                raise ValueError(
                    f"InfoGAILTrainer: expert {key!r} has shape {tuple(expert.get(key).shape)}, "
                    f"the env's has trailing dim {spec[key].shape[-1]}"
                )

    def pretrain_bc(self) -> list[float]:
        """Behaviour cloning with random codes (the authors' initialisation of the policy)."""
        losses = bc_pretrain(
            self.policy,
            self.expert_data,
            self.latent,
            epochs=self.config.bc_epochs,
            batch_size=self.config.bc_batch_size,
            lr=self.config.bc_lr,
            seed=self.config.seed,
            device=self.device,
        )
        self.collector.update_policy_weights_()
        return losses

    @_timed("collect")
    def collect(self) -> TensorDictBase:
        """One batch of trajectories ``[n_envs, T]`` from the policy (codes held per episode)."""
        if self._closed:
            raise RuntimeError("InfoGAILTrainer: collect() after close(): the collector is shut")
        if self._collector_iter is None:
            self._collector_iter = iter(self.collector)
        batch = next(self._collector_iter).to(self.device)
        self.frames += batch.numel()
        if self.config.termination == "forbid":
            terminated = batch.get(("next", "terminated"), None)
            if terminated is not None and bool(terminated.any()):
                raise RuntimeError(
                    f"InfoGAILTrainer: {int(terminated.sum())} step(s) of this batch terminated "
                    "early, and trainer.termination='forbid' (the task said its episodes only "
                    "end at the horizon). " + TERMINATION_HELP
                )
        return batch

    def rollout_stats(self, batch: TensorDictBase) -> dict[str, float]:
        """``rollout/<name>`` of the ``rollout_metrics`` of the collected batch (none without)."""
        if self.rollout_metrics is None:
            return {}
        return {f"rollout/{k}": float(v) for k, v in self.rollout_metrics(batch).items()}

    def extend_generated(self, batch: TensorDictBase) -> None:
        """Add the keys D and Q read (:attr:`generated_keys`) of ``batch`` to the buffer.

        The buffer is emptied first when RB is off.
        """
        if not self.config.replay_buffer:
            self.generated_buffer.empty()
        self.generated_buffer.extend(batch.select(*self.generated_keys).reshape(-1))

    def critic_steps(self) -> int:
        """Critic steps this iteration: ``critic_steps`` plus a warm-up that decays to zero."""
        c = self.config
        if c.critic_warmup_iterations > 0 and self.iteration < c.critic_warmup_iterations:
            left = 1 - self.iteration / c.critic_warmup_iterations
            return c.critic_steps + round(c.critic_warmup_steps * left)
        return c.critic_steps

    @_timed("critic")
    def update_critic(self) -> dict[str, float]:
        """``critic_steps()`` steps of the critic on generated vs expert minibatches."""
        stats: dict[str, float] = {}
        for _ in range(self.critic_steps()):
            n = self.config.critic_batch_size
            pairs = TensorDict(
                generated=self._sample(self.generated_buffer, self.generated_keys, n),
                expert=self._sample(self.expert_buffer, self.critic.in_keys, n),
            )
            out = self.critic_loss(pairs)
            self.critic_optim.zero_grad()
            out["loss_critic"].backward()
            self.critic_optim.step()
            if self.config.critic_loss == "wgan":
                self.critic_loss.clip_weights()
            stats = {k: float(v.detach()) for k, v in out.items()}
        return stats

    @_timed("posterior")
    def update_posterior(self) -> dict[str, float]:
        """``posterior_steps`` Adam steps of Q on generated pairs.

        With ``lambda_info = 0`` (GAIL) Q is still fit, as a probe of how identifiable the codes
        are from behaviour (its posterior accuracy is reported); it never enters the reward.
        """
        stats: dict[str, float] = {}
        for _ in range(self.config.posterior_steps):
            sample = self._sample(
                self.generated_buffer, self.generated_keys, self.config.posterior_batch_size
            )
            out = self.posterior_loss(sample)
            self.posterior_optim.zero_grad()
            out["loss_posterior"].backward()
            self.posterior_optim.step()
            stats = {k: float(v.detach()) for k, v in out.items()}
        return stats

    @_timed("rewards")
    @torch.no_grad()
    def compute_rewards(self, batch: TensorDictBase) -> dict[str, float]:
        """Rewrite ``("next", "reward")`` with the updated D and Q (and lambda0 env reward)."""
        self.critic_reward(batch)
        if self.config.lambda_info > 0:
            self.posterior_reward(batch)
        if self.config.lambda_env != 0:
            self.reward_augmentation(batch)
        terms = batch["next", "reward_terms"]
        stats = {f"reward_{name}": float(terms[name].mean()) for name in terms.keys()}
        stats["reward"] = float(batch["next", "reward"].mean())
        return stats

    @_timed("policy")
    def update_policy(self, batch: TensorDictBase) -> dict[str, float]:
        """GAE with V(s, c), then a TRPO step and value regression (or PPO epochs)."""
        with torch.no_grad():
            self.gae(batch)
        flat = batch.reshape(-1)
        if self.ppo_loss is not None:
            stats = self._ppo_epochs(flat)
            self.collector.update_policy_weights_()
            return stats
        stats = self.trpo_update(flat)
        stats.update(self.update_value(flat))
        self.collector.update_policy_weights_()
        return stats

    def trpo_update(
        self, flat: TensorDictBase, *, fisher_stride: int | None = None
    ) -> dict[str, float]:
        """One TRPO step of the policy on a flat batch with advantages, as configured
        (``fisher_stride``: the config's unless given)."""
        c = self.config
        return trpo_step(
            self.trpo_loss,
            flat,
            max_kl=c.max_kl,
            damping=c.cg_damping,
            cg_iters=c.cg_iters,
            backtracks=c.line_search_steps,
            backtrack_ratio=c.line_search_ratio,
            fisher_stride=c.fisher_stride if fisher_stride is None else int(fisher_stride),
        )

    def update_value(self, flat: TensorDictBase) -> dict[str, float]:
        """Regress V(s, c) on the GAE value targets."""
        c = self.config
        loss_value = torch.zeros((), device=self.device)
        target = flat.get("value_target")
        data = flat.select(*self.value.in_keys)
        for _ in range(c.value_epochs):
            for idx in torch.randperm(flat.shape[0]).split(c.value_minibatch):
                pred = self.value(data[idx].clone()).get("state_value")
                loss_value = (pred - target[idx]).pow(2).mean()
                self.value_optim.zero_grad()
                loss_value.backward()
                self.value_optim.step()
        return {"loss_value": float(loss_value.detach())}

    def _ppo_epochs(self, flat: TensorDictBase) -> dict[str, float]:
        c = self.config
        out = None
        for _ in range(c.ppo_epochs):
            for idx in torch.randperm(flat.shape[0]).split(c.ppo_minibatch):
                out = self.ppo_loss(flat[idx])
                loss = sum(v for k, v in out.items() if k.startswith("loss_"))
                self.ppo_optim.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.ppo_loss.parameters(), 1.0)
                self.ppo_optim.step()
        return {k: float(v.detach()) for k, v in out.items() if v.numel() == 1}

    def train_iteration(self) -> dict[str, float]:
        """One full iteration; returns its statistics (also logged)."""
        t0 = time.perf_counter()
        self.step_times.clear()
        batch = self.collect()
        self._run_hooks("after_collect", batch)
        stats = self.rollout_stats(batch)
        self.extend_generated(batch)
        stats.update(self.update_critic())
        stats.update(self.update_posterior())
        stats.update(self.compute_rewards(batch))
        self._run_hooks("after_rewards", batch)
        stats.update(self.update_policy(batch))
        self.iteration += 1
        stats["iteration"] = self.iteration
        stats["frames"] = self.frames
        stats["iteration_time"] = time.perf_counter() - t0
        stats.update({f"time/{step}": seconds for step, seconds in self.step_times.items()})
        if self.evaluate_fn is not None and self.config.eval_every > 0:
            if self.iteration % self.config.eval_every == 0:
                stats.update(
                    {
                        f"eval/{k}": v
                        for k, v in self.evaluate_fn(self).items()
                        if isinstance(v, (int, float)) and v is not None
                    }
                )
        self._run_hooks("after_iteration", stats)
        self._log(stats)
        self.history.append(stats)
        if self.run_dir is not None and self.config.checkpoint_every > 0:
            if self.iteration % self.config.checkpoint_every == 0:
                self.save_checkpoint(self.run_dir / "checkpoint.pt")
        return stats

    def train(self, iterations: int | None = None) -> list[dict[str, float]]:
        """Run iterations until ``iterations`` (default ``config.iterations``) are done in all."""
        total = self.config.iterations if iterations is None else iterations
        todo = range(self.iteration, total)
        bar = None
        if self.config.progress_bar:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, initial=self.iteration, desc="infogail", leave=False)
        try:
            for _ in todo:
                stats = self.train_iteration()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(
                        {
                            k: f"{stats[k]:.3g}"
                            for k in ("reward", "posterior_accuracy")
                            if k in stats
                        }
                    )
        except BaseException:
            # an error (or Ctrl-C) must not leave collector workers running
            self.close()
            raise
        finally:
            if bar is not None:
                bar.close()
        return self.history

    def close(self) -> None:
        """Shut the collector down (its workers, if any); the trainer cannot collect after."""
        if self._closed:
            return
        self._closed = True
        self._collector_iter = None
        self.collector.shutdown()

    def __enter__(self) -> InfoGAILTrainer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def wall_time_s(self) -> float:
        """Wall seconds of the run so far: those carried from a resumed checkpoint plus this
        process's since :attr:`clock_start` (time spent after the last checkpoint of a killed
        start is not counted: it was redone)."""
        return self.wall_time_carried_s + time.perf_counter() - self.clock_start

    def _log(self, stats: dict[str, float]) -> None:
        if self.logger is None:
            return
        for k, v in stats.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.logger.log_scalar(k, v, step=self.iteration)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything an exact resume needs: networks, optimisers, buffers, RNG states."""
        state = {
            "iteration": self.iteration,
            "frames": self.frames,
            "wall_time_s": self.wall_time_s,
            "history": self.history,
            "config": asdict(self.config),
            "policy": self.policy.state_dict(),
            "value": self.value.state_dict(),
            "critic": self.critic.state_dict(),
            "posterior": self.posterior.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "posterior_optim": self.posterior_optim.state_dict(),
            "generated_buffer": self.generated_buffer.state_dict(),
            "rng": {
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                "latent": self.latent.generator.get_state(),
                "env": _env_generators_state(self._stepped_env()),
                "env_numpy": [g.bit_generator.state for g in _gym_generators(self._stepped_env())],
            },
        }
        if self.ppo_loss is None:
            state["value_optim"] = self.value_optim.state_dict()
        else:
            state["ppo_optim"] = self.ppo_optim.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration = int(state["iteration"])
        self.frames = int(state["frames"])
        self.wall_time_carried_s = float(state.get("wall_time_s", 0.0))  # older: not kept
        self.history = list(state["history"])
        self.policy.load_state_dict(state["policy"])
        self.value.load_state_dict(state["value"])
        self.critic.load_state_dict(state["critic"])
        self.posterior.load_state_dict(state["posterior"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.posterior_optim.load_state_dict(state["posterior_optim"])
        self.generated_buffer.load_state_dict(state["generated_buffer"])
        if self.ppo_loss is None:
            self.value_optim.load_state_dict(state["value_optim"])
        else:
            self.ppo_optim.load_state_dict(state["ppo_optim"])
        # The collector resets every env at the start of each batch, so restoring the RNG
        # states makes the next batch the one an uninterrupted run would have collected.
        torch.set_rng_state(state["rng"]["torch"])
        cuda = state["rng"].get("cuda")
        if cuda is not None and torch.cuda.is_available():
            count = torch.cuda.device_count()
            if len(cuda) != count:
                logger.warning(
                    "InfoGAILTrainer: the checkpoint holds the RNG states of %d CUDA devices, "
                    "this machine has %d: the resume is not exact",
                    len(cuda),
                    count,
                )
            for index, cuda_state in enumerate(cuda[:count]):
                torch.cuda.set_rng_state(cuda_state, index)
        self.latent.generator.set_state(state["rng"]["latent"])
        _set_env_generators_state(self._stepped_env(), state["rng"]["env"])
        _set_gym_generators_state(self._stepped_env(), state["rng"].get("env_numpy"))
        self.collector.update_policy_weights_()

    def _stepped_env(self) -> EnvBase:
        """The env the collector steps (a single-process collector's own), else ``env``."""
        env = getattr(self.collector, "env", None)
        return env if isinstance(env, EnvBase) else self.env

    def save_checkpoint(self, path: str | os.PathLike) -> Path:
        """Write the state atomically (temp file in the same folder, then ``os.replace``)."""
        state = self.state_dict()
        return atomic_write(path, lambda f: torch.save(state, f))

    def load_checkpoint(self, path: str | os.PathLike) -> None:
        """Restore a checkpoint written by :meth:`save_checkpoint`."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"InfoGAILTrainer: no checkpoint at {path}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as err:  # torch raises several types for a damaged file
            raise ValueError(f"InfoGAILTrainer: cannot read checkpoint {path}: {err}") from err
        self.load_state_dict(state)


def _key(key: NestedKey) -> NestedKey:
    """``key`` as ``TensorDict.keys(True)`` gives it: a 1-tuple becomes its string."""
    if isinstance(key, tuple) and len(key) == 1:
        return key[0]
    return key


def _unique(keys: Sequence[NestedKey]) -> list[NestedKey]:
    out: list[NestedKey] = []
    for k in map(_key, keys):
        if k not in out:
            out.append(k)
    return out


def _env_generators(env: EnvBase) -> list[torch.Generator]:
    """The base env's generator, then those of the env's LatentCode transforms."""
    codes: list[torch.Generator] = []
    base = env
    while hasattr(base, "base_env"):
        todo = [base.transform]
        while todo:
            t = todo.pop(0)
            if isinstance(t, Compose):
                todo[:0] = list(t.transforms)
            elif isinstance(t, LatentCode):
                codes.append(t.generator)
        base = base.base_env
    gen = getattr(base, "generator", None)
    return ([gen] if isinstance(gen, torch.Generator) else []) + codes


def _env_generators_state(env: EnvBase) -> list[torch.Tensor]:
    return [g.get_state() for g in _env_generators(env)]


def _set_env_generators_state(env: EnvBase, states: list[torch.Tensor]) -> None:
    for g, s in zip(_env_generators(env), states, strict=False):
        g.set_state(s)


def _base_env(env: EnvBase) -> EnvBase:
    """``env`` without its ``TransformedEnv`` layers."""
    while hasattr(env, "base_env"):
        env = env.base_env
    return env


def _gym_generators(env: EnvBase) -> list[np.random.Generator]:
    """The numpy generators of a gymnasium-backed base env, one per (sub-)env of a
    ``SyncVectorEnv``: what draws each episode's scenario at reset (highway-env draws all of
    its randomness from the env's ``np_random``). Empty for other envs."""
    gym_env = getattr(_base_env(env), "_env", None)
    if isinstance(gym_env, gymnasium.vector.SyncVectorEnv):
        return [e.unwrapped.np_random for e in gym_env.envs]
    if isinstance(gym_env, gymnasium.Env):
        return [gym_env.unwrapped.np_random]
    return []


def _set_gym_generators_state(env: EnvBase, states: list[dict] | None) -> None:
    generators = _gym_generators(env)
    if not generators:
        return
    if states is None or len(states) != len(generators):
        logger.warning(
            "InfoGAILTrainer: the checkpoint holds the RNG states of %s gymnasium envs, the "
            "env has %d: the resume draws other episodes than an uninterrupted run would",
            "no" if states is None else len(states),
            len(generators),
        )
        return
    for g, s in zip(generators, states, strict=True):
        g.bit_generator.state = s

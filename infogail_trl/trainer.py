"""``InfoGAILTrainer``: collector + replay buffers + losses + optimisers, one iteration at a time.

The iteration (DESIGN.md; paper, Algorithm 2), each step a method of its own:

    batch = trainer.collect()                  # codes drawn at reset, held per episode
    trainer.extend_generated(batch)            # generated-sample replay buffer (or this batch)
    trainer.update_critic()                    # n_critic steps, WGAN: RMSprop + weight clipping
    trainer.update_posterior()                 # n_post steps, Adam on -log Q(c|s,a)
    trainer.compute_rewards(batch)             # -D + lambda1 log Q (+ lambda0 env reward)
    trainer.update_policy(batch)               # GAE(V(s,c)), then TRPO (or PPO); value step

GAIL is the same trainer with ``lambda_info=0``; BC is :meth:`pretrain_bc` alone.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from infogail_trl._atomic import atomic_write
from infogail_trl.modules.posterior import Posterior
from infogail_trl.objectives.bc import bc_pretrain
from infogail_trl.objectives.infogail_loss import InfoGAILLoss
from infogail_trl.objectives.trpo import TRPOLoss, trpo_step
from infogail_trl.transforms.critic_reward import CriticReward
from infogail_trl.transforms.latent_code import LatentCode
from infogail_trl.transforms.posterior_reward import PosteriorReward
from infogail_trl.transforms.reward_augmentation import RewardAugmentation

__all__ = ["HOOKS", "InfoGAILTrainer", "TrainerConfig", "POLICY_OPTIMIZERS"]

POLICY_OPTIMIZERS = ("trpo", "ppo")
# hook name -> what the hook is called with
HOOKS = {
    "after_collect": "(trainer, batch): may inspect or edit the batch before any update",
    "after_rewards": "(trainer, batch): the rewards the policy step will see are written",
    "after_iteration": "(trainer, stats): the iteration's statistics, before they are logged",
}
_GENERATED_KEYS = ("observation", "aux", "features", "pixels", "action", "latent")


@dataclass
class TrainerConfig:
    """Hyperparameters of :class:`InfoGAILTrainer` (defaults: the circles task)."""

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


class InfoGAILTrainer:
    """Trains pi(a|s,c) against expert demonstrations with InfoGAIL (or GAIL with lambda_info=0).

    Args:
        env: the batched ``TransformedEnv`` the collector steps (it must contain ``latent``).
        latent: the env's :class:`LatentCode` transform.
        policy, value, critic, posterior: the four networks (see :mod:`infogail_trl.modules`).
        expert: expert (s, a) pairs, flat or ``[episodes, T]``; ``mode`` is never read.
        config: the hyperparameters.
        logger: a torchrl logger (``log_scalar(name, value, step)``) or None.
        run_dir: where checkpoints go (None: no checkpoints).
        evaluate_fn: ``evaluate_fn(trainer) -> dict`` called every ``eval_every`` iterations.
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
        expert: TensorDictBase,
        config: TrainerConfig,
        logger: Any = None,
        run_dir: str | os.PathLike | None = None,
        evaluate_fn: Callable[[InfoGAILTrainer], dict] | None = None,
    ) -> None:
        config.validate()
        self.config = config
        self.latent = latent
        self.policy = policy
        self.value = value
        self.critic = critic
        self.posterior = posterior
        self.logger = logger
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.evaluate_fn = evaluate_fn
        self.iteration = 0
        self.frames = 0
        self._hooks: dict[str, list[Callable[..., Any]]] = {name: [] for name in HOOKS}
        self.history: list[dict[str, float]] = []
        torch.manual_seed(config.seed)
        latent.manual_seed(config.seed)

        self.env = env
        self.env.set_seed(config.seed)
        self._check_expert(expert)
        self.collector = Collector(
            self.env,
            policy,
            frames_per_batch=config.frames_per_batch,
            total_frames=-1,
            reset_at_each_iter=True,
            auto_register_policy_transforms=False,
            exploration_type=ExplorationType.RANDOM,
        )
        self._collector_iter = None

        expert = expert.reshape(-1) if expert.ndim != 1 else expert
        keys = [k for k in _GENERATED_KEYS if k in expert.keys() and k != "latent"]
        self.expert_data = expert.select(*keys).clone()
        self.expert_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(self.expert_data.shape[0]),
            batch_size=config.critic_batch_size,
        )
        self.expert_buffer.extend(self.expert_data)
        capacity = config.replay_buffer_size if config.replay_buffer else config.frames_per_batch
        self.generated_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(max(capacity, config.frames_per_batch)),
            batch_size=config.critic_batch_size,
        )

        self.loss = InfoGAILLoss(
            critic,
            posterior,
            critic_loss=config.critic_loss,
            clip_value=config.critic_clip,
            gp_coef=config.critic_gp_coef,
        )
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
        )
        self.posterior_reward = PosteriorReward(posterior, coef=config.lambda_info)
        self.reward_augmentation = RewardAugmentation(coef=config.lambda_env)
        self.gae = GAE(
            gamma=config.gamma, lmbda=config.gae_lambda, value_network=value, average_gae=False
        )
        if config.policy_optimizer == "trpo":
            self.trpo_loss = TRPOLoss(policy, entropy_coeff=config.entropy_coef)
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
            )
            self.ppo_optim = torch.optim.Adam(self.ppo_loss.parameters(), lr=config.ppo_lr)

    def register_hook(self, name: str, fn: Callable[..., Any]) -> None:
        """Call ``fn`` at point ``name`` of every iteration (see :data:`HOOKS`)."""
        if name not in HOOKS:
            raise ValueError(f"register_hook: unknown hook {name!r}; expected one of {list(HOOKS)}")
        self._hooks[name].append(fn)

    def _run_hooks(self, name: str, *args: Any) -> None:
        for fn in self._hooks[name]:
            fn(self, *args)

    # ------------------------------------------------------------------ the iteration, step by step
    def _check_expert(self, expert: TensorDictBase) -> None:
        needed = [k for k in self.critic.in_keys if k not in expert.keys(True)]
        if needed:
            raise KeyError(
                f"InfoGAILTrainer: the expert data lacks {needed} needed by the critic "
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
        return bc_pretrain(
            self.policy,
            self.expert_data,
            self.latent,
            epochs=self.config.bc_epochs,
            batch_size=self.config.bc_batch_size,
            lr=self.config.bc_lr,
            seed=self.config.seed,
        )

    def collect(self) -> TensorDictBase:
        """One batch of trajectories ``[n_envs, T]`` from the policy (codes held per episode)."""
        if self._collector_iter is None:
            self._collector_iter = iter(self.collector)
        batch = next(self._collector_iter)
        self.frames += batch.numel()
        return batch

    def extend_generated(self, batch: TensorDictBase) -> None:
        """Add ``batch`` to the generated-sample buffer (emptied first when RB is off)."""
        if not self.config.replay_buffer:
            self.generated_buffer.empty()
        keys = [k for k in _GENERATED_KEYS if k in batch.keys()]
        self.generated_buffer.extend(batch.select(*keys).reshape(-1))

    def critic_steps(self) -> int:
        """Critic steps this iteration: ``critic_steps`` plus a warm-up that decays to zero."""
        c = self.config
        if c.critic_warmup_iterations > 0 and self.iteration < c.critic_warmup_iterations:
            left = 1 - self.iteration / c.critic_warmup_iterations
            return c.critic_steps + round(c.critic_warmup_steps * left)
        return c.critic_steps

    def update_critic(self) -> dict[str, float]:
        """``critic_steps()`` steps of the critic on generated vs expert minibatches."""
        stats: dict[str, float] = {}
        for _ in range(self.critic_steps()):
            out = self.loss.critic_loss(self.generated_buffer.sample(), self.expert_buffer.sample())
            self.critic_optim.zero_grad()
            out["loss_critic"].backward()
            self.critic_optim.step()
            if self.config.critic_loss == "wgan":
                self.loss.clip_critic_weights()
            stats = {k: float(v.detach()) for k, v in out.items()}
        return stats

    def update_posterior(self) -> dict[str, float]:
        """``posterior_steps`` Adam steps of Q on generated pairs.

        With ``lambda_info = 0`` (GAIL) Q is still fit, as a probe of how identifiable the codes
        are from behaviour (its posterior accuracy is reported); it never enters the reward.
        """
        stats: dict[str, float] = {}
        for _ in range(self.config.posterior_steps):
            sample = self.generated_buffer.sample(self.config.posterior_batch_size)
            out = self.loss.posterior_loss(sample)
            self.posterior_optim.zero_grad()
            out["loss_posterior"].backward()
            self.posterior_optim.step()
            stats = {k: float(v.detach()) for k, v in out.items()}
        return stats

    @torch.no_grad()
    def compute_rewards(self, batch: TensorDictBase) -> dict[str, float]:
        """Rewrite ``("next", "reward")`` with the updated D and Q (and lambda0 env reward)."""
        self.critic_reward(batch)
        stats = {"reward_critic": float(batch["next", "reward"].mean())}
        if self.config.normalize_critic_reward:
            r = batch["next", "reward"]
            batch["next", "reward"] = (r - r.mean()) / (r.std() + 1e-8)
        if self.config.lambda_info > 0:
            before = batch["next", "reward"].clone()
            self.posterior_reward(batch)
            stats["reward_info"] = float((batch["next", "reward"] - before).mean())
        if self.config.lambda_env != 0:
            self.reward_augmentation(batch)
        stats["reward"] = float(batch["next", "reward"].mean())
        return stats

    def update_policy(self, batch: TensorDictBase) -> dict[str, float]:
        """GAE with V(s, c), then a TRPO step and value regression (or PPO epochs)."""
        with torch.no_grad():
            self.gae(batch)
        flat = batch.reshape(-1)
        if self.ppo_loss is not None:
            return self._ppo_epochs(flat)
        stats = trpo_step(
            self.trpo_loss,
            flat,
            max_kl=self.config.max_kl,
            damping=self.config.cg_damping,
            cg_iters=self.config.cg_iters,
            backtracks=self.config.line_search_steps,
            backtrack_ratio=self.config.line_search_ratio,
        )
        stats.update(self.update_value(flat))
        return stats

    def update_value(self, flat: TensorDictBase) -> dict[str, float]:
        """Regress V(s, c) on the GAE value targets."""
        c = self.config
        loss_value = torch.zeros(())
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
        batch = self.collect()
        self._run_hooks("after_collect", batch)
        self.extend_generated(batch)
        stats: dict[str, float] = {}
        stats.update(self.update_critic())
        stats.update(self.update_posterior())
        stats.update(self.compute_rewards(batch))
        self._run_hooks("after_rewards", batch)
        stats.update(self.update_policy(batch))
        self.iteration += 1
        stats["iteration"] = self.iteration
        stats["frames"] = self.frames
        stats["iteration_time"] = time.perf_counter() - t0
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
        for _ in todo:
            stats = self.train_iteration()
            if bar is not None:
                bar.update(1)
                bar.set_postfix(
                    {k: f"{stats[k]:.3g}" for k in ("reward", "posterior_accuracy") if k in stats}
                )
        if bar is not None:
            bar.close()
        return self.history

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
                "latent": self.latent.generator.get_state(),
                "env": _env_generators_state(self.env),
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
        self.latent.generator.set_state(state["rng"]["latent"])
        _set_env_generators_state(self.env, state["rng"]["env"])
        self.collector.update_policy_weights_()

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


def _env_generators(env: EnvBase) -> list[torch.Generator]:
    base = env
    while hasattr(base, "base_env"):
        base = base.base_env
    gen = getattr(base, "generator", None)
    return [gen] if isinstance(gen, torch.Generator) else []


def _env_generators_state(env: EnvBase) -> list[torch.Tensor]:
    return [g.get_state() for g in _env_generators(env)]


def _set_env_generators_state(env: EnvBase, states: list[torch.Tensor]) -> None:
    for g, s in zip(_env_generators(env), states, strict=False):
        g.set_state(s)

"""From a (hydra) config to the parts of a run: env, latent code, networks, expert data, trainer.

The CLI, :func:`load_run`, the notebook and the benchmark all build through these functions, so
a run folder's ``config.yaml`` is enough to rebuild what was trained.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.modules import ProbabilisticActor

from infogail_trl.envs.circles import HISTORY, CirclesEnv
from infogail_trl.experts.circles import DEFAULT_CIRCLE_MODES
from infogail_trl.modules import make_critic, make_policy, make_posterior, make_value
from infogail_trl.modules.posterior import Posterior
from infogail_trl.trainer import InfoGAILTrainer, TrainerConfig
from infogail_trl.transforms.latent_code import LatentCode

__all__ = [
    "Networks",
    "LoadedRun",
    "build_env",
    "build_networks",
    "build_trainer",
    "load_expert_demos",
    "load_run",
    "trainer_config",
]

KNOWN_ENVS = ("circles",)


def _env_cfg(cfg: DictConfig) -> DictConfig:
    if "env" not in cfg or cfg.env is None:
        raise KeyError("config: missing the 'env' group (e.g. env=circles)")
    if cfg.env.name not in KNOWN_ENVS:
        raise ValueError(f"config: unknown env.name {cfg.env.name!r}; expected one of {KNOWN_ENVS}")
    return cfg.env


def trainer_config(cfg: DictConfig) -> TrainerConfig:
    """``cfg.trainer`` (plus ``cfg.seed``) as a :class:`TrainerConfig`; unknown keys are errors."""
    fields = {f.name for f in dataclasses.fields(TrainerConfig)}
    values = OmegaConf.to_container(cfg.get("trainer", {}), resolve=True)
    unknown = sorted(set(values) - fields)
    if unknown:
        raise KeyError(
            f"config: unknown trainer option(s) {unknown}; valid options: {sorted(fields)}"
        )
    values["seed"] = int(cfg.get("seed", values.get("seed", 0)))
    env_cfg = _env_cfg(cfg)
    whole_episodes = int(env_cfg.n_envs) * int(env_cfg.horizon)
    if values.get("frames_per_batch") is None:
        values["frames_per_batch"] = whole_episodes  # one episode per env per iteration
    elif int(values["frames_per_batch"]) % whole_episodes:
        raise ValueError(
            f"config: trainer.frames_per_batch={values['frames_per_batch']} must be a multiple of "
            f"env.n_envs * env.horizon = {whole_episodes} (whole episodes, codes held per episode)"
        )
    config = TrainerConfig(**values)
    config.validate()
    return config


def build_latent(cfg: DictConfig, *, seed: int = 0) -> LatentCode:
    """The latent code transform of ``cfg.latent``."""
    lat = cfg.latent
    return LatentCode(
        int(lat.dim),
        prior=str(lat.get("prior", "categorical")),
        probs=lat.get("probs", None),
        seed=seed,
    )


def build_env(
    cfg: DictConfig,
    *,
    batch_size: int | None = None,
    latent: LatentCode | None = None,
    seed: int = 0,
) -> TransformedEnv:
    """The batched env with its latent code transform (``latent`` reused when given)."""
    env_cfg = _env_cfg(cfg)
    n = int(env_cfg.n_envs if batch_size is None else batch_size)
    base = CirclesEnv(
        batch_size=n,
        horizon=int(env_cfg.horizon),
        speed=float(env_cfg.speed),
        start_noise=float(env_cfg.get("start_noise", 0.0)),
        seed=seed,
    )
    return TransformedEnv(base, latent if latent is not None else build_latent(cfg, seed=seed))


def env_factory(cfg: DictConfig, latent: LatentCode) -> Callable[[int], EnvBase]:
    """``factory(batch_size)``: a fresh env holding ``latent`` (moved out of its previous env).

    For evaluation rollouts: fixing a code on ``latent`` then applies to the env just built.
    """

    def factory(batch_size: int) -> EnvBase:
        latent.reset_parent()
        return build_env(cfg, batch_size=batch_size, latent=latent)

    return factory


@dataclass
class Networks:
    """The four networks of a run."""

    policy: ProbabilisticActor
    value: TensorDictModuleBase
    critic: TensorDictModuleBase
    posterior: Posterior


def build_networks(cfg: DictConfig) -> Networks:
    """Policy, value, critic and posterior for the env of ``cfg`` (sizes from ``cfg.model``)."""
    _env_cfg(cfg)
    m = cfg.model
    obs_dim, action_dim, latent_dim = 2 * HISTORY, 2, int(cfg.latent.dim)
    discrete = str(cfg.latent.get("prior", "categorical")) == "categorical"
    hidden = tuple(m.hidden)
    act = str(m.activation)
    return Networks(
        policy=make_policy(
            observation_dim=obs_dim,
            action_dim=action_dim,
            latent_dim=latent_dim,
            hidden=hidden,
            activation=act,
            log_std=float(m.log_std),
            learn_std=bool(m.learn_std),
            bounded=bool(m.get("bounded", False)),
        ),
        value=make_value(
            observation_dim=obs_dim, latent_dim=latent_dim, hidden=hidden, activation=act
        ),
        critic=make_critic(
            observation_dim=obs_dim,
            action_dim=action_dim,
            hidden=tuple(m.get("critic_hidden", hidden)),
            activation=str(m.get("critic_activation", act)),
        ),
        posterior=make_posterior(
            observation_dim=obs_dim,
            action_dim=action_dim,
            latent_dim=latent_dim,
            discrete=discrete,
            hidden=tuple(m.get("posterior_hidden", hidden)),
            activation=str(m.get("posterior_activation", act)),
        ),
    )


def load_expert_demos(cfg: DictConfig) -> TensorDictBase:
    """The expert (s, a) pairs of ``cfg.env.demos``: read from MCAP, recorded on first use."""
    from infogail_trl.data import ensure_circles_demos, load_demos

    demos = _env_cfg(cfg).demos
    path = Path(str(demos.path))
    if not path.is_absolute():
        path = Path(str(cfg.get("data_root", os.getcwd()))) / path
    ensure_circles_demos(
        path,
        episodes_per_mode=int(demos.episodes_per_mode),
        horizon=int(cfg.env.horizon),
        speed=float(cfg.env.speed),
        seed=int(demos.seed),
    )
    return load_demos(path, keys=["observation", "action", "mode"])


def build_trainer(
    cfg: DictConfig,
    *,
    run_dir: str | os.PathLike | None = None,
    logger: Any = None,
    expert: TensorDictBase | None = None,
    evaluate: bool = True,
) -> InfoGAILTrainer:
    """The :class:`InfoGAILTrainer` of ``cfg`` (expert data loaded unless given)."""
    config = trainer_config(cfg)
    torch.manual_seed(config.seed)
    latent = build_latent(cfg, seed=config.seed)
    env = build_env(cfg, latent=latent, seed=config.seed)
    nets = build_networks(cfg)
    expert = load_expert_demos(cfg) if expert is None else expert
    evaluate_fn = None
    if evaluate:
        evaluate_fn = make_evaluate_fn(cfg, expert=expert)
    return InfoGAILTrainer(
        env=env,
        latent=latent,
        policy=nets.policy,
        value=nets.value,
        critic=nets.critic,
        posterior=nets.posterior,
        expert=expert,
        config=config,
        logger=logger,
        run_dir=run_dir,
        evaluate_fn=evaluate_fn,
    )


def evaluate_policy(
    cfg: DictConfig,
    *,
    policy: ProbabilisticActor,
    posterior: Posterior | None,
    expert: TensorDictBase,
    return_positions: bool = False,
) -> dict[str, Any]:
    """Posterior accuracy on ``expert`` and per-code rollout metrics, as ``cfg.eval`` says.

    Rollouts sample the policy (``eval.deterministic=false``, the default): a code that does
    not select a mode then shows as a mixture of modes, which is what code consistency measures.
    """
    from infogail_trl import evaluation

    settings = cfg.get("eval", {})
    eval_latent = build_latent(cfg)
    return evaluation.evaluate_circles(
        policy=policy,
        posterior=posterior,
        env_factory=env_factory(cfg, eval_latent),
        latent=eval_latent,
        expert=expert,
        modes=DEFAULT_CIRCLE_MODES,
        episodes_per_code=int(settings.get("episodes_per_code", 30)),
        steps=int(cfg.env.horizon),
        seed=int(cfg.get("seed", 0)),
        deterministic=bool(settings.get("deterministic", False)),
        return_positions=return_positions,
    )


def make_evaluate_fn(
    cfg: DictConfig, *, expert: TensorDictBase, full: bool = False
) -> Callable[[InfoGAILTrainer], dict]:
    """``fn(trainer) -> metrics``: posterior accuracy, and (``full``) per-code rollout metrics."""
    from infogail_trl import evaluation

    def evaluate_fn(trainer: InfoGAILTrainer) -> dict:
        if full or cfg.get("eval", {}).get("rollouts_during_training", False):
            return evaluate_policy(
                cfg,
                policy=trainer.policy,
                posterior=trainer.posterior,
                expert=expert,
                return_positions=full,
            )
        acc, _ = evaluation.posterior_accuracy(trainer.posterior, expert)
        return {"posterior_accuracy": acc}

    return evaluate_fn


@dataclass
class LoadedRun:
    """A trained run, rebuilt from its folder by :func:`load_run`."""

    run_dir: Path
    config: DictConfig
    policy: ProbabilisticActor
    posterior: Posterior
    critic: TensorDictModuleBase
    value: TensorDictModuleBase
    latent: LatentCode
    metrics: Mapping[str, Any] | None

    def make_env(self, batch_size: int = 1) -> TransformedEnv:
        """A fresh env of the run's config whose latent code is this run's ``latent``."""
        return build_env(self.config, batch_size=batch_size, latent=self.latent)

    def env_factory_for(self, latent: LatentCode) -> Callable[[int], EnvBase]:
        """``factory(batch_size)``: fresh envs holding ``latent`` (for evaluation rollouts)."""
        return env_factory(self.config, latent)

    def expert(self) -> TensorDictBase:
        """The run's expert demonstrations (with their ``mode`` labels, for evaluation)."""
        return load_expert_demos(self.config)


def load_run(run_dir: str | os.PathLike) -> LoadedRun:
    """Rebuild a trained run: its policy (and D, Q, V) and a factory for its env.

    Example:
        >>> from infogail_trl import load_run  # doctest: +SKIP
        >>> run = load_run("outputs/circles")  # doctest: +SKIP
        >>> env = run.make_env(batch_size=3)  # doctest: +SKIP
        >>> with run.latent.fixed(run.latent.one_hot(0)):  # doctest: +SKIP
        ...     rollout = env.rollout(128, run.policy)
    """
    run_dir = Path(run_dir)
    cfg_path, ckpt_path = run_dir / "config.yaml", run_dir / "checkpoint.pt"
    for p in (cfg_path, ckpt_path):
        if not p.is_file():
            raise FileNotFoundError(f"load_run: {run_dir} is not a run folder (no {p.name})")
    cfg = OmegaConf.load(cfg_path)
    nets = build_networks(cfg)
    try:
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise ValueError(f"load_run: cannot read {ckpt_path}: {err}") from err
    for name in ("policy", "posterior", "critic", "value"):
        getattr(nets, name).load_state_dict(state[name])
    metrics = None
    if (run_dir / "metrics.json").is_file():
        import json

        metrics = json.loads((run_dir / "metrics.json").read_text())
    return LoadedRun(
        run_dir=run_dir,
        config=cfg,
        policy=nets.policy,
        posterior=nets.posterior,
        critic=nets.critic,
        value=nets.value,
        latent=build_latent(cfg, seed=int(cfg.get("seed", 0))),
        metrics=metrics,
    )

"""From a (hydra) config to the parts of a run: task, env, code, networks, collector, trainer.

The CLI, :func:`load_run`, the notebook and the benchmark all build through these functions, so
a run folder's ``config.yaml`` is enough to rebuild what was trained. Nothing here knows which
task runs: the task comes from ``env.task`` (:func:`~infogail_trl.tasks.load_task`).
"""

from __future__ import annotations

import dataclasses
import json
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

from infogail_trl.evaluation.rollouts import find_latent
from infogail_trl.modules import (
    fit_critic_inputs,
    make_critic,
    make_policy,
    make_posterior,
    make_value,
)
from infogail_trl.modules.posterior import Posterior
from infogail_trl.tasks.base import EnvFactory, Task, load_task, make_latent
from infogail_trl.trainer import InfoGAILTrainer, TrainerConfig, resolve_device
from infogail_trl.transforms.latent_code import LatentCode

__all__ = [
    "Networks",
    "LoadedRun",
    "build_collector",
    "build_env",
    "build_networks",
    "build_task",
    "build_trainer",
    "compose_config",
    "evaluate_policy",
    "load_expert_demos",
    "load_run",
    "make_env_fn",
    "make_evaluate_fn",
    "resume_run_dir",
    "trainer_config",
]


def resume_run_dir(resume: str | None, default: str) -> str:
    """The run folder of a run: the checkpoint's folder when resuming, else ``default``.

    Registered as the ``${infogail.run_dir:resume,default}`` resolver of ``hydra.run.dir``, so a
    resumed run writes into the folder it continues (``resume`` may name the checkpoint or its
    folder).

    Example:
        >>> resume_run_dir(None, "outputs/new")
        'outputs/new'
    """
    if resume is None or str(resume) in ("", "None", "null"):
        return str(default)
    path = Path(str(resume))
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(f"resume={resume}: no checkpoint at {path}")
    return str(path.parent)


OmegaConf.register_new_resolver("infogail.run_dir", resume_run_dir, replace=True)


def compose_config(*overrides: str) -> DictConfig:
    """The config that ``infogail-train <overrides>`` composes (``configs/``), for a notebook.

    Example:
        >>> cfg = compose_config("experiment=circles_gail", "seed=3")
        >>> cfg.name, cfg.seed, cfg.trainer.lambda_info
        ('circles_gail', 3, 0.0)
    """
    from hydra import compose, initialize_config_dir

    from infogail_trl.cli.train import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _env_cfg(cfg: DictConfig) -> DictConfig:
    if "env" not in cfg or cfg.env is None:
        raise KeyError("config: missing the 'env' group (e.g. env=circles)")
    return cfg.env


def build_task(cfg: DictConfig) -> Task:
    """The task of ``cfg.env`` (its ``task`` field is the class's import path).

    Example:
        >>> task = build_task(compose_config("experiment=pass"))
        >>> type(task).__name__, task.n_envs, task.horizon
        ('PassTask', 10, 100)
    """
    return load_task(OmegaConf.to_container(_env_cfg(cfg), resolve=True))


def _num_workers(cfg: DictConfig) -> int:
    collector = cfg.get("collector", None) or {}
    return int(collector.get("num_workers", 1))


def trainer_config(cfg: DictConfig) -> TrainerConfig:
    """``cfg.trainer`` (plus ``cfg.seed``, ``cfg.device``) as a :class:`TrainerConfig`.

    Unknown keys are errors. ``frames_per_batch`` defaults to one episode per env of every
    collector worker: ``num_workers * env.n_envs * env.horizon``.

    Example:
        >>> config = trainer_config(compose_config("experiment=circles", "env.n_envs=4"))
        >>> config.frames_per_batch, config.critic_loss
        (512, 'gan')
    """
    fields = {f.name for f in dataclasses.fields(TrainerConfig)}
    values = OmegaConf.to_container(cfg.get("trainer", {}), resolve=True)
    unknown = sorted(set(values) - fields)
    if unknown:
        raise KeyError(
            f"config: unknown trainer option(s) {unknown}; valid options: {sorted(fields)}"
        )
    values["seed"] = int(cfg.get("seed", values.get("seed", 0)))
    if "device" in fields and cfg.get("device", None) is not None:
        values["device"] = str(cfg.device)
    task = build_task(cfg)
    workers = _num_workers(cfg)
    whole_episodes = workers * task.n_envs * task.horizon
    if values.get("frames_per_batch") is None:
        values["frames_per_batch"] = whole_episodes  # one episode per env per iteration
    elif int(values["frames_per_batch"]) % whole_episodes:
        raise ValueError(
            f"config: trainer.frames_per_batch={values['frames_per_batch']} must be a multiple of "
            f"collector.num_workers * env.n_envs * env.horizon = {workers} * {task.n_envs} * "
            f"{task.horizon} = {whole_episodes} (whole episodes, codes held per episode)"
        )
    config = TrainerConfig(**values)
    config.validate()
    return config


def build_latent(cfg: DictConfig, *, seed: int = 0) -> LatentCode:
    """The latent code transform of ``cfg.latent``."""
    return make_latent(cfg.latent, seed=seed)


def make_env_fn(cfg: DictConfig, *, task: Task | None = None) -> EnvFactory:
    """The picklable ``create_env_fn(seed)`` of ``cfg``: one worker's env and its LatentCode.

    Example:
        >>> make_env_fn(compose_config("experiment=circles"))(seed=0).batch_size
        torch.Size([32])
    """
    task = build_task(cfg) if task is None else task
    return task.env_factory(OmegaConf.to_container(cfg.latent, resolve=True))


def build_env(
    cfg: DictConfig,
    *,
    batch_size: int | None = None,
    latent: LatentCode | None = None,
    seed: int = 0,
    task: Task | None = None,
    device: torch.device | str | None = None,
) -> TransformedEnv:
    """The task's batched env with its latent code transform (``latent`` reused when given).

    Example:
        >>> env = build_env(compose_config("experiment=circles"), batch_size=4, seed=0)
        >>> env.rollout(3)["latent"].shape  # 4 envs, 3 steps, a one-hot code of 3
        torch.Size([4, 3, 3])
    """
    task = build_task(cfg) if task is None else task
    return task.make_env(
        batch_size=batch_size,
        seed=seed,
        latent=latent if latent is not None else build_latent(cfg, seed=seed),
        device=device,
    )


def env_factory(cfg: DictConfig, latent: LatentCode) -> Callable[[int], EnvBase]:
    """``factory(batch_size)``: a fresh env holding ``latent`` (moved out of its previous env).

    For evaluation rollouts: fixing a code on ``latent`` then applies to the env just built.
    """
    task = build_task(cfg)

    def factory(batch_size: int) -> EnvBase:
        latent.reset_parent()
        return build_env(cfg, batch_size=batch_size, latent=latent, task=task)

    return factory


@dataclass
class Networks:
    """The four networks of a run."""

    policy: ProbabilisticActor
    value: TensorDictModuleBase
    critic: TensorDictModuleBase
    posterior: Posterior


#: The keys of ``cfg.model`` (``configs/model/*.yaml``); keys a config leaves out take the
#: builders' defaults (layouts ``concat``; conv 256-256 for pi and V, 32-64-128 for D and Q).
MODEL_KEYS = (
    "hidden",
    "critic_hidden",
    "posterior_hidden",
    "activation",
    "critic_activation",
    "posterior_activation",
    "layout",
    "value_layout",
    "conv_channels",
    "conv_strides",
    "critic_conv_channels",
    "critic_conv_strides",
    "posterior_conv_channels",
    "posterior_conv_strides",
    "log_std",
    "learn_std",
    "bounded",
    "head_init_std",
    "policy_aux_index",
    "posterior_aux_index",
    "posterior_action_index",
    "critic_standardize_vectors",
)


def _model_options(cfg: DictConfig) -> dict[str, Any]:
    """``cfg.model`` as a plain dict; unknown keys are errors naming the valid ones."""
    if "model" not in cfg or cfg.model is None:
        raise KeyError("config: missing the 'model' section (configs/model/, e.g. model=mlp)")
    m = OmegaConf.to_container(cfg.model, resolve=True)
    unknown = sorted(set(m) - set(MODEL_KEYS))
    if unknown:
        raise KeyError(
            f"config: unknown model option(s) {unknown}; valid options: {sorted(MODEL_KEYS)}"
        )
    return m


def _conv_options(m: Mapping[str, Any], prefix: str, *fallbacks: str) -> dict[str, Any]:
    """``conv_channels`` / ``conv_strides`` of the first of ``prefix, *fallbacks`` that sets them.

    None set: ``{}`` (the builder's default trunk).
    """
    for p in (prefix, *fallbacks):
        channels, strides = m.get(f"{p}conv_channels"), m.get(f"{p}conv_strides")
        if (channels is None) != (strides is None):
            raise KeyError(
                f"config: model.{p}conv_channels and model.{p}conv_strides go together "
                f"(got {channels!r} and {strides!r})"
            )
        if channels is not None:
            return {
                "conv_channels": tuple(int(c) for c in channels),
                "conv_strides": tuple(int(s) for s in strides),
            }
    return {}


def build_networks(cfg: DictConfig, *, task: Task | None = None) -> Networks:
    """Policy, value, critic and posterior for the task of ``cfg`` (sizes from ``cfg.model``).

    The inputs (keys, shapes, action size) come from the task's
    :attr:`~infogail_trl.tasks.Task.inputs`; the layout from ``cfg.model``
    (``configs/model/mlp.yaml``: the circles MLPs; ``configs/model/visual.yaml``: the authors'
    visual networks). Options a config leaves out (e.g. a run folder's ``config.yaml`` written
    before they existed) keep the builders' defaults.

    Example:
        >>> nets = build_networks(compose_config("experiment=circles"))
        >>> nets.policy.in_keys, nets.critic.out_keys
        (['observation', 'latent'], ['critic_score'])
    """
    task = build_task(cfg) if task is None else task
    inputs = task.inputs
    m = _model_options(cfg)
    latent_dim, action_dim = int(cfg.latent.dim), int(inputs.action_dim)
    discrete = str(cfg.latent.get("prior", "categorical")) == "categorical"
    hidden = tuple(m["hidden"])
    act = str(m["activation"])
    log_std = m["log_std"]
    log_std = [float(v) for v in log_std] if isinstance(log_std, list) else float(log_std)
    head_init_std = m.get("head_init_std")
    state, critic_state = inputs.state_kwargs(critic=False), inputs.state_kwargs(critic=True)
    return Networks(
        policy=make_policy(
            **state,
            action_dim=action_dim,
            latent_dim=latent_dim,
            hidden=hidden,
            activation=act,
            log_std=log_std,
            learn_std=bool(m["learn_std"]),
            bounded=bool(m.get("bounded", False)),
            layout=str(m.get("layout", "concat")),
            head_init_std=None if head_init_std is None else float(head_init_std),
            aux_index=m.get("policy_aux_index"),
            **_conv_options(m, ""),
        ),
        value=make_value(
            **state,
            latent_dim=latent_dim,
            hidden=hidden,
            activation=act,
            layout=str(m.get("value_layout", "concat")),
            **_conv_options(m, ""),
        ),
        critic=make_critic(
            **critic_state,
            action_dim=action_dim,
            hidden=tuple(m.get("critic_hidden", hidden)),
            activation=str(m.get("critic_activation", act)),
            standardize_vectors=bool(m.get("critic_standardize_vectors")),
            **_conv_options(m, "critic_"),
        ),
        posterior=make_posterior(
            **critic_state,
            action_dim=action_dim,
            latent_dim=latent_dim,
            discrete=discrete,
            hidden=tuple(m.get("posterior_hidden", hidden)),
            activation=str(m.get("posterior_activation", act)),
            aux_index=m.get("posterior_aux_index"),
            action_index=m.get("posterior_action_index"),
            **_conv_options(m, "posterior_", "critic_"),
        ),
    )


def load_expert_demos(
    cfg: DictConfig, *, task: Task | None = None, split: str = "all"
) -> TensorDictBase:
    """The task's expert (s, a) pairs (with ``mode`` labels), recorded on first use.

    ``split``: ``"all"``, ``"train"`` (what the trainer imitates) or ``"heldout"`` (what the
    posterior is scored on), as :meth:`~infogail_trl.tasks.Task.split_demos` divides them.

    Example:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()  # the demonstrations are recorded there on first use
        >>> cfg = compose_config("experiment=circles", f"data_root={root}")
        >>> demos = load_expert_demos(cfg)
        >>> demos["mode"].unique().tolist(), demos.shape  # 3 modes x 20 demos x 128 steps
        ([0, 1, 2], torch.Size([7680]))
    """
    task = build_task(cfg) if task is None else task
    if split not in _SPLITS:
        raise ValueError(f"load_expert_demos: split must be one of {_SPLITS}, got {split!r}")
    demos = task.load_demos(data_root=cfg.get("data_root", None))
    return demos if split == "all" else task.split_demos(demos)[_SPLITS.index(split) - 1]


_SPLITS = ("all", "train", "heldout")


def build_collector(
    cfg: DictConfig,
    *,
    create_env_fn: EnvFactory,
    policy: TensorDictModuleBase,
    config: TrainerConfig,
    device: torch.device | None = None,
) -> Any:
    """The collector of ``cfg.collector`` (``kind``, ``num_workers``, Ray options).

    ``kind: single`` gives None: the trainer's own single-process ``Collector`` on its env.
    Other kinds come from :func:`infogail_trl.collectors.make_collector`, worker ``i`` building
    ``create_env_fn(seed + i)``.
    """
    section = cfg.get("collector", None)
    settings = OmegaConf.to_container(section, resolve=True) if section is not None else {}
    kind = str(settings.pop("kind", "single"))
    num_workers = int(settings.pop("num_workers", 1))
    if kind == "single" and num_workers == 1:
        return None
    from infogail_trl.collectors import make_collector

    ray_init_config = dict(settings.pop("ray_init_config", None) or {})
    address = settings.pop("address", None)
    if address is not None:
        ray_init_config["address"] = str(address)
    task = create_env_fn.task
    return make_collector(
        kind,
        create_env_fn=create_env_fn,
        policy=policy,
        frames_per_batch=config.frames_per_batch,
        num_workers=num_workers,
        seed=config.seed,
        device=device,
        ray_init_config=ray_init_config or None,
        episode_frames=create_env_fn.batch_size * task.horizon,
        **settings,
    )


def build_trainer(
    cfg: DictConfig,
    *,
    run_dir: str | os.PathLike | None = None,
    logger: Any = None,
    expert: TensorDictBase | None = None,
    heldout: TensorDictBase | None = None,
    evaluate: bool = True,
) -> InfoGAILTrainer:
    """The :class:`InfoGAILTrainer` of ``cfg``.

    ``expert``: the demonstrations to imitate, ``heldout``: those the posterior is scored on
    during training; both default to the task's split (:meth:`~infogail_trl.tasks.Task.
    split_demos`) of its demonstrations.

    Example:
        >>> from infogail_trl.experts import collect_circles_demos
        >>> cfg = compose_config(
        ...     "experiment=circles", "env.n_envs=4", "trainer.bc_epochs=1",
        ...     "trainer.progress_bar=false")
        >>> demos = collect_circles_demos(episodes_per_mode=2, seed=0)
        >>> with build_trainer(cfg, expert=demos, evaluate=False) as trainer:
        ...     bc_losses = trainer.pretrain_bc()
        ...     stats = trainer.train_iteration()  # the paper's iteration, one step per line
        >>> trainer.iteration, stats["frames"]
        (1, 512)
    """
    config = trainer_config(cfg)
    device = resolve_device(str(cfg.get("device", "auto")))
    torch.manual_seed(config.seed)
    task = build_task(cfg)
    create_env_fn = make_env_fn(cfg, task=task)
    env = create_env_fn(config.seed)
    latent = find_latent(env)
    nets = build_networks(cfg, task=task)
    if expert is None:
        expert, split_heldout = task.split_demos(load_expert_demos(cfg, task=task))
        heldout = split_heldout if heldout is None else heldout
    heldout = expert if heldout is None else heldout
    fit_critic_inputs(nets.critic, expert)
    evaluate_fn = make_evaluate_fn(cfg, expert=heldout) if evaluate else None
    collector = build_collector(
        cfg, create_env_fn=create_env_fn, policy=nets.policy, config=config, device=device
    )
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
        collector=collector,
        device=device,
        can_terminate=task.can_terminate,
        rollout_metrics=task.rollout_metrics,
    )


def _module_device(module: Any) -> torch.device | None:
    params = module.parameters() if isinstance(module, torch.nn.Module) else iter(())
    param = next(params, None)
    return None if param is None or param.device.type == "cpu" else param.device


def evaluate_policy(
    cfg: DictConfig,
    *,
    policy: ProbabilisticActor,
    posterior: Posterior | None,
    expert: TensorDictBase,
    return_trajectories: bool = False,
    task: Task | None = None,
) -> dict[str, Any]:
    """Posterior accuracy on ``expert`` and the task's per-code rollout metrics (``cfg.eval``).

    ``eval.episodes_per_code`` rollouts per code of ``env.horizon`` steps, seeded with ``seed +
    eval.seed_offset`` (``"eval_seed"``; an offset far from the training envs' seeds: held-out
    scenarios);
    actions are sampled (``eval.deterministic=false``, the default): a code that does not select
    a mode then shows as a mixture of modes, which is what code consistency measures.
    ``eval.mean_action_rollouts=true`` rolls the same scenarios out once more with the policy's
    mean action and adds their scores under ``"mean_action"`` (a dict: the same keys as the
    task's rollout metrics, no posterior): how much of a crash rate is the policy's own
    exploration noise. ``return_trajectories=True`` adds ``"trajectories"``: what
    :meth:`~infogail_trl.tasks.Task.trajectories` keeps of the rollouts (not JSON-serialisable).

    Example:
        >>> from infogail_trl.experts import collect_circles_demos
        >>> cfg = compose_config("experiment=circles", "eval.episodes_per_code=2",
        ...                      "eval.mean_action_rollouts=true")
        >>> nets = build_networks(cfg)  # untrained: Q near chance, the codes select no circle
        >>> m = evaluate_policy(cfg, policy=nets.policy, posterior=nets.posterior,
        ...                     expert=collect_circles_demos(episodes_per_mode=2, horizon=16))
        >>> m["episodes_per_code"], m["deterministic"], m["mean_action"]["deterministic"]
        (2, False, True)
        >>> 0.0 <= m["posterior_accuracy"] <= 1.0, len(m["mean_action"]["trajectory_mode"])
        (True, 6)
    """
    from infogail_trl import evaluation

    task = build_task(cfg) if task is None else task
    settings = cfg.get("eval", {})
    device = _module_device(policy)
    deterministic = bool(settings.get("deterministic", False))
    rollouts = dict(
        policy=policy,
        env_factory=lambda n: build_env(cfg, batch_size=n, task=task, device=device),
        latent=build_latent(cfg),
        expert=expert,
        mode_metrics=task.mode_metrics,
        episodes_per_code=int(settings.get("episodes_per_code", 30)),
        steps=task.horizon,
        seed=int(cfg.get("seed", 0)) + int(settings.get("seed_offset", 0)),
    )

    def scores(**options: Any) -> dict[str, Any]:
        out = evaluation.evaluate_codes(**rollouts, **options)
        out["eval_seed"] = out.pop("seed")  # the run's own seed is the training's
        return out

    metrics = scores(
        posterior=posterior, deterministic=deterministic, return_rollout=return_trajectories
    )
    if bool(settings.get("mean_action_rollouts", False)) and not deterministic:
        again = scores(posterior=None, deterministic=True)
        metrics["mean_action"] = {
            k: v for k, v in again.items() if k not in evaluation.POSTERIOR_METRICS
        }
    if return_trajectories:
        rollout = metrics.pop("rollout")
        metrics["trajectories"] = {k: v.cpu() for k, v in task.trajectories(rollout).items()}
    return metrics


def make_evaluate_fn(
    cfg: DictConfig, *, expert: TensorDictBase, full: bool = False
) -> Callable[[InfoGAILTrainer], dict]:
    """``fn(trainer) -> metrics``: posterior accuracy, and (``full``) per-code rollout metrics."""
    from infogail_trl import evaluation

    task = build_task(cfg)

    def evaluate_fn(trainer: InfoGAILTrainer) -> dict:
        if full or cfg.get("eval", {}).get("rollouts_during_training", False):
            return evaluate_policy(
                cfg, policy=trainer.policy, posterior=trainer.posterior, expert=expert, task=task
            )
        categorical = cfg.latent.get("prior", "categorical") == "categorical"
        if categorical and not evaluation.selects_codes(int(cfg.latent.dim)):
            return {}  # one code: nothing for Q to recognise
        acc, _ = evaluation.posterior_accuracy(trainer.posterior, expert)
        return {"posterior_accuracy": acc}

    return evaluate_fn


@dataclass
class LoadedRun:
    """A trained run, rebuilt from its folder by :func:`load_run`.

    ``latent`` is a :class:`LatentCode` of the run's config attached to no env: use it for codes
    (``one_hot``, ``sample``) or as :func:`~infogail_trl.evaluation.rollout_codes`' ``latent``.
    Each :meth:`make_env` env holds a code transform of its own.
    """

    run_dir: Path
    config: DictConfig
    task: Task
    policy: ProbabilisticActor
    posterior: Posterior
    critic: TensorDictModuleBase
    value: TensorDictModuleBase
    latent: LatentCode
    metrics: Mapping[str, Any] | None

    def make_env(
        self,
        batch_size: int = 1,
        *,
        code: torch.Tensor | list[float] | None = None,
        seed: int | None = None,
    ) -> TransformedEnv:
        """A fresh env of the run's task with its own :class:`LatentCode`; callable any number
        of times.

        ``code``: fix the env's code for good (e.g. ``run.latent.one_hot(k)``); otherwise codes
        are drawn at each reset, or fixed for a while with ``find_latent(env).fixed(code)``.
        ``seed``: of the env and its code (default: the run's seed).
        """
        seed = int(self.config.get("seed", 0)) if seed is None else int(seed)
        env = build_env(self.config, batch_size=batch_size, seed=seed, task=self.task)
        if code is not None:
            find_latent(env).fix(code)
        return env

    def env_factory_for(self, latent: LatentCode) -> Callable[[int], EnvBase]:
        """``factory(batch_size)``: fresh envs holding ``latent`` (for evaluation rollouts)."""
        return env_factory(self.config, latent)

    def expert(self, split: str = "heldout") -> TensorDictBase:
        """The run's expert demonstrations (with their ``mode`` labels, for evaluation):
        by default those held out of its training (all of them where none were)."""
        return load_expert_demos(self.config, task=self.task, split=split)


def load_run(run_dir: str | os.PathLike) -> LoadedRun:
    """Rebuild a trained run: its policy (and D, Q, V), its task and fresh envs of it.

    Roll it out as the metrics do: one code held per env, actions SAMPLED from the policy
    (``ExplorationType.RANDOM``; the mean action is ``ExplorationType.DETERMINISTIC``).

    Example:
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from infogail_trl import load_run
        >>> run = load_run("outputs/circles_infogail/seed0_...")  # doctest: +SKIP
        >>> env = run.make_env(batch_size=3, code=run.latent.one_hot(0))  # doctest: +SKIP
        >>> with set_exploration_type(ExplorationType.RANDOM):  # doctest: +SKIP
        ...     rollout = env.rollout(run.task.horizon, run.policy, break_when_any_done=False)
    """
    run_dir = Path(run_dir)
    cfg_path, ckpt_path = run_dir / "config.yaml", run_dir / "checkpoint.pt"
    for p in (cfg_path, ckpt_path):
        if not p.is_file():
            raise FileNotFoundError(f"load_run: {run_dir} is not a run folder (no {p.name})")
    cfg = OmegaConf.load(cfg_path)
    task = build_task(cfg)
    nets = build_networks(cfg, task=task)
    try:
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise ValueError(f"load_run: cannot read {ckpt_path}: {err}") from err
    for name in ("policy", "posterior", "critic", "value"):
        getattr(nets, name).load_state_dict(state[name])
    metrics = None
    if (run_dir / "metrics.json").is_file():
        metrics = json.loads((run_dir / "metrics.json").read_text())
    return LoadedRun(
        run_dir=run_dir,
        config=cfg,
        task=task,
        policy=nets.policy,
        posterior=nets.posterior,
        critic=nets.critic,
        value=nets.value,
        latent=build_latent(cfg, seed=int(cfg.get("seed", 0))),
        metrics=metrics,
    )

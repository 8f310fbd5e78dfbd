"""``infogail-train``: a hydra-configured training run that writes a complete run folder.

    infogail-train experiment=circles seed=3
    infogail-train experiment=circles_gail policy_opt=ppo trainer.iterations=40
    infogail-train experiment=circles resume=outputs/.../checkpoint.pt trainer.iterations=200

The run folder holds ``config.yaml`` (resolved), ``logs/`` (CSV), ``checkpoint.pt``,
``metrics.json``, ``report.md`` and ``figures/``. A resumed run continues in its checkpoint's
folder and appends to its logs; its config must be the checkpoint folder's ``config.yaml`` up to
:data:`RESUME_MUTABLE` (or ``resume_allow_config_change=true``, or a list of the fields that may
differ).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from infogail_trl._threads import torch_threads
from infogail_trl.experiment import (
    build_task,
    build_trainer,
    evaluate_policy,
    load_expert_demos,
    resume_run_dir,
)

__all__ = [
    "CONFIG_DIR",
    "RESUME_MUTABLE",
    "ResumeConfigError",
    "check_resume_config",
    "config_differences",
    "main",
    "run_training",
]

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"

#: Config fields (and sections) that a resumed run may change: the budget, bookkeeping, where
#: data is read from, and evaluation settings; everything else must match the checkpoint's run.
RESUME_MUTABLE = (
    "resume",
    "resume_allow_config_change",
    "data_root",
    "threads",
    "logger",
    "eval",
    "trainer.iterations",
    "trainer.progress_bar",
    "trainer.eval_every",
    "trainer.checkpoint_every",
)


class ResumeConfigError(ValueError):
    """A resumed run's config differs from its checkpoint's in fields that must not change."""


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out if out or not prefix else {prefix[:-1]: {}}
    return {prefix[:-1]: value}


def _covered(key: str, fields: Sequence[str]) -> bool:
    return any(key == f or key.startswith(f + ".") for f in fields)


def config_differences(
    old: Mapping[str, Any], new: Mapping[str, Any], *, ignore: Sequence[str] = RESUME_MUTABLE
) -> dict[str, tuple[Any, Any]]:
    """``{dotted.field: (old, new)}`` for every leaf that differs, fields under ``ignore`` aside.

    A field missing on one side shows as ``"<missing>"``; missing on one side and null on the
    other is no difference (an option added later with a null default reads as unset, as its
    absence does: a run folder written before it existed still matches).

    Example:
        >>> config_differences({"seed": 0, "trainer": {"iterations": 3, "critic_lr": 1e-3}},
        ...                    {"seed": 0, "trainer": {"iterations": 9, "critic_lr": 5e-4}})
        {'trainer.critic_lr': (0.001, 0.0005)}
    """
    a, b = _flatten(old), _flatten(new)
    missing = "<missing>"
    pairs = {key: (a.get(key, missing), b.get(key, missing)) for key in sorted(set(a) | set(b))}
    return {
        key: (x, y)
        for key, (x, y) in pairs.items()
        if not _covered(key, ignore)
        and x != y
        and not (x in (missing, None) and y in (missing, None))
    }


def _checkpoint_path(resume: str | Path) -> Path:
    """The checkpoint file of ``resume`` (a checkpoint, or a run folder's ``checkpoint.pt``)."""
    resume_run_dir(str(resume), "")  # raises if there is no checkpoint
    path = Path(resume)
    return path / "checkpoint.pt" if path.is_dir() else path


def check_resume_config(cfg: DictConfig, checkpoint: str | Path) -> None:
    """Refuse to resume ``checkpoint`` (or its folder) under a config it was not trained with.

    The reference is the ``config.yaml`` next to the checkpoint (else the checkpoint's own
    trainer config). ``cfg.resume_allow_config_change``: ``true`` accepts any difference, a list
    of fields (or sections) accepts those.

    Raises:
        ResumeConfigError: naming each differing field with both values.
    """
    checkpoint = _checkpoint_path(checkpoint)
    new = OmegaConf.to_container(cfg, resolve=True)
    reference = checkpoint.parent / "config.yaml"
    if reference.is_file():
        old = OmegaConf.to_container(OmegaConf.load(reference), resolve=False)
        source = str(reference)
    else:
        from infogail_trl.experiment import trainer_config

        state = torch.load(checkpoint, map_location="cpu", weights_only=False, mmap=True)
        old = {"trainer": dict(state.get("config", {}))}
        new = {"trainer": dataclasses.asdict(trainer_config(cfg))}
        source = f"{checkpoint} (its trainer config; no config.yaml beside it)"
    allow = cfg.get("resume_allow_config_change", False)
    if allow is True:
        return
    allowed = list(RESUME_MUTABLE)
    if allow:
        if isinstance(allow, str):
            allow = [allow]
        allowed += [str(f) for f in allow]
    diff = config_differences(old, new, ignore=allowed)
    if diff:
        listed = "; ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in ((k, *v) for k, v in diff.items()))
        raise ResumeConfigError(
            f"resume={checkpoint}: the config differs from the run's ({source}) in "
            f"{sorted(diff)}: {listed}. Resume with the checkpoint's config, or accept the "
            "change explicitly: resume_allow_config_change=true (any field) or "
            f"resume_allow_config_change=[{','.join(sorted(diff))}]"
        )


def _make_logger(cfg: DictConfig, run_dir: Path) -> Any:
    backend = str(cfg.get("logger", {}).get("backend", "csv"))
    if backend == "none":
        return None
    if backend == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name="logs", log_dir=str(run_dir))
    if backend == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name="logs", log_dir=str(run_dir))
    raise ValueError(f"config: unknown logger.backend {backend!r}; expected csv, tensorboard, none")


def _truncate_csv_logs(run_dir: Path, iteration: int) -> None:
    """Drop CSV log rows logged after ``iteration`` (a run killed after its last checkpoint;
    ``-1``: every row, for a fresh run in a folder an earlier start left logs in).

    torchrl's ``CSVLogger`` appends to existing files, so the resumed run's rows follow.
    """
    for path in (run_dir / "logs" / "scalars").rglob("*.csv"):
        lines = path.read_text().splitlines(keepends=True)
        kept = [ln for ln in lines if ln.strip() and int(float(ln.split(",", 1)[0])) <= iteration]
        if len(kept) != len(lines):
            path.write_text("".join(kept))


def run_training(cfg: DictConfig, run_dir: str | Path) -> dict[str, Any]:
    """Train as ``cfg`` says, evaluate, and write the run folder; returns the metrics.

    With ``cfg.resume`` (a checkpoint or its folder) the config is first checked against the
    checkpoint's (:func:`check_resume_config`), then training continues from it, appending to
    the CSV logs in ``run_dir``; without, CSV logs already in ``run_dir`` (an earlier start,
    killed before its first checkpoint, or a run replaced) are emptied first. Torch's intra-op
    threads are held at ``cfg.threads`` for the whole run
    (:func:`~infogail_trl._threads.torch_threads`) and restored on return.
    """
    with torch_threads(int(cfg.get("threads", 1))):
        return _run_training(cfg, run_dir)


def _run_training(cfg: DictConfig, run_dir: str | Path) -> dict[str, Any]:
    from infogail_trl import evaluation

    run_dir = Path(run_dir)
    resume = cfg.get("resume", None)
    checkpoint = None
    if resume:
        checkpoint = _checkpoint_path(resume)
        check_resume_config(cfg, checkpoint)
    run_dir.mkdir(parents=True, exist_ok=True)
    if checkpoint is None:  # a fresh run replaces the logs of an earlier start in its folder
        _truncate_csv_logs(run_dir, -1)
    config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    (run_dir / "config.yaml").write_text(config_yaml)
    t0 = time.perf_counter()
    task = build_task(cfg)
    # the posterior is scored on demonstrations held out of training (env.demos.heldout_share)
    expert_with_modes, heldout = task.split_demos(load_expert_demos(cfg, task=task))
    trainer = build_trainer(
        cfg,
        run_dir=run_dir,
        logger=_make_logger(cfg, run_dir),
        expert=expert_with_modes,
        heldout=heldout,
    )
    trainer.clock_start = t0  # the run's time includes building the task and its demos
    with trainer:
        expert = trainer.expert_data
        if checkpoint is not None:
            trainer.load_checkpoint(checkpoint)
            _truncate_csv_logs(run_dir, trainer.iteration)
        else:
            bc_losses = trainer.pretrain_bc()
            trainer.history.append({"bc_final_loss": bc_losses[-1]} if bc_losses else {})
        if cfg.algo.get("adversarial", True):
            trainer.train()
        trainer.save_checkpoint(run_dir / "checkpoint.pt")
        train_time, carried = trainer.wall_time_s, trainer.wall_time_carried_s

    metrics = evaluate_policy(
        cfg,
        policy=trainer.policy,
        posterior=trainer.posterior if cfg.algo.get("adversarial", True) else None,
        expert=heldout,
        return_trajectories=True,
        task=task,
    )
    metrics.update(
        {
            "name": str(cfg.name),
            "algo": str(cfg.algo.name),
            "seed": int(cfg.seed),
            "iterations": trainer.iteration,
            "env_frames": trainer.frames,
            "train_wall_time_s": round(train_time, 2),
            "train_wall_time_carried_s": round(carried, 2),
            "expert_pairs": int(expert.shape[0]),
            "heldout_pairs": int(heldout.shape[0]) if heldout is not expert_with_modes else 0,
        }
    )
    trajectories = metrics.pop("trajectories")
    torch.save(trajectories, run_dir / "eval_trajectories.pt")
    figures = task.figures(trajectories, out_dir=run_dir / "figures", label=str(cfg.algo.name))
    evaluation.write_report(
        run_dir, metrics=metrics, config_yaml=config_yaml, figures=figures, title=str(cfg.name)
    )
    print(json.dumps({k: v for k, v in metrics.items() if not isinstance(v, (list, dict))}))
    print(f"report: {run_dir / 'report.md'}", file=sys.stderr)
    return metrics


def _check_config_dir() -> None:
    if not (CONFIG_DIR / "config.yaml").is_file():
        sys.exit(
            f"infogail-train: configs not found at {CONFIG_DIR}; install the project in editable "
            "mode from its checkout (make install, or pip install -e .)"
        )


@hydra.main(config_path=str(CONFIG_DIR), config_name="config", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    try:
        run_training(cfg, HydraConfig.get().runtime.output_dir)
    except (ResumeConfigError, FileNotFoundError) as err:
        sys.exit(f"infogail-train: {err}")


def main() -> None:
    """Console entry point of ``infogail-train``."""
    _check_config_dir()
    _hydra_main()


if __name__ == "__main__":
    main()

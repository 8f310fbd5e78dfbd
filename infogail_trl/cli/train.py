"""``infogail-train``: a hydra-configured training run that writes a complete run folder.

    infogail-train experiment=circles seed=3
    infogail-train experiment=circles_gail policy_opt=ppo trainer.iterations=40
    infogail-train experiment=circles resume=outputs/.../checkpoint.pt

The run folder holds ``config.yaml`` (resolved), ``logs/`` (CSV), ``checkpoint.pt``,
``metrics.json``, ``report.md`` and ``figures/``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from infogail_trl.experiment import build_trainer, evaluate_policy, load_expert_demos

__all__ = ["CONFIG_DIR", "main", "run_training"]

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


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


def run_training(cfg: DictConfig, run_dir: str | Path) -> dict[str, Any]:
    """Train as ``cfg`` says, evaluate, and write the run folder; returns the metrics."""
    from infogail_trl import evaluation

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(cfg.get("threads", 1)))
    config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    (run_dir / "config.yaml").write_text(config_yaml)
    t0 = time.perf_counter()
    expert_with_modes = load_expert_demos(cfg)
    trainer = build_trainer(
        cfg, run_dir=run_dir, logger=_make_logger(cfg, run_dir), expert=expert_with_modes
    )
    expert = trainer.expert_data
    resume = cfg.get("resume", None)
    if resume:
        trainer.load_checkpoint(resume)
    else:
        bc_losses = trainer.pretrain_bc()
        trainer.history.append({"bc_final_loss": bc_losses[-1]} if bc_losses else {})
    if cfg.algo.get("adversarial", True):
        trainer.train()
    trainer.save_checkpoint(run_dir / "checkpoint.pt")
    train_time = time.perf_counter() - t0

    metrics = evaluate_policy(
        cfg,
        policy=trainer.policy,
        posterior=trainer.posterior if cfg.algo.get("adversarial", True) else None,
        expert=expert_with_modes,
        return_positions=True,
    )
    metrics.update(
        {
            "name": str(cfg.name),
            "algo": str(cfg.algo.name),
            "seed": int(cfg.seed),
            "iterations": trainer.iteration,
            "env_frames": trainer.frames,
            "train_wall_time_s": round(train_time, 2),
            "expert_pairs": int(expert.shape[0]),
        }
    )
    positions, code_index = metrics.pop("positions"), metrics.pop("code_index")
    torch.save({"positions": positions, "code_index": code_index}, run_dir / "eval_trajectories.pt")
    figures = [
        evaluation.trajectory_figure(
            positions,
            code_index,
            run_dir / "figures" / "trajectories.png",
            title=f"{cfg.algo.name}: trajectories by code",
        )
    ]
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

    run_training(cfg, HydraConfig.get().runtime.output_dir)


def main() -> None:
    """Console entry point of ``infogail-train``."""
    _check_config_dir()
    _hydra_main()


if __name__ == "__main__":
    main()

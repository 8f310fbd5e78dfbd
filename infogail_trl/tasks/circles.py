"""The paper's synthetic task (section 4.1): three circles through the origin (config: env=circles).

The whole task is this module plus ``configs/env/circles.yaml`` (``task:
infogail_trl.tasks.circles:CirclesTask``): the env is :class:`~infogail_trl.envs.CirclesEnv`, the
expert the scripted :class:`~infogail_trl.experts.CirclesExpert` (recorded to MCAP on first use
through the ``circles`` recorder), and a rollout follows the expert mode whose circle best fits
its path (:mod:`infogail_trl.evaluation.circles`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from infogail_trl.envs.circles import HISTORY, CirclesEnv
from infogail_trl.evaluation.circles import circle_mode_metrics, trajectory_positions
from infogail_trl.evaluation.figures import compare_figure, trajectory_figure
from infogail_trl.experts.circles import DEFAULT_CIRCLE_MODES
from infogail_trl.tasks.base import Task, TaskInputs

__all__ = ["CirclesTask"]


class CirclesTask(Task):
    """Three circles: ``CirclesEnv``, the scripted three-mode expert, circle-fit mode metrics.

    Config (``configs/env/circles.yaml``): ``n_envs``, ``horizon``, ``speed``, ``start_noise``,
    ``demos`` (``path``, ``episodes_per_mode``, ``seed``); ``tolerance`` (optional, 0.5): the
    largest relative circle error of a rollout that follows a mode.

    Example:
        >>> import torch
        >>> from infogail_trl.experts import collect_circles_demos
        >>> task = CirclesTask({"n_envs": 2, "horizon": 128, "speed": 0.02})
        >>> demos = collect_circles_demos(episodes_per_mode=1, horizon=128)
        >>> m = task.mode_metrics(demos, demos["mode"][:, 0], 3)  # the expert as the policy
        >>> m["modes_reproduced"], m["code_consistency"], task.inputs.observation_shape
        (3, 1.0, (10,))
    """

    can_terminate: ClassVar[bool] = False
    summary_metrics: ClassVar[tuple[str, ...]] = ("circle_fit_error",)

    @property
    def inputs(self) -> TaskInputs:
        return TaskInputs(action_dim=2, observation_shape=(2 * HISTORY,))

    def make_base_env(
        self, *, batch_size: int, seed: int, device: torch.device | str | None = None
    ) -> EnvBase:
        return CirclesEnv(
            batch_size=batch_size,
            horizon=self.horizon,
            speed=float(self.config.get("speed", 0.02)),
            start_noise=float(self.config.get("start_noise", 0.0)),
            device=device,
            seed=seed,
        )

    def ensure_demos(self, path: Path) -> Path:
        from infogail_trl.data import ensure_circles_demos

        demos = self.config.get("demos") or {}
        return ensure_circles_demos(
            path,
            episodes_per_mode=int(demos.get("episodes_per_mode", 20)),
            horizon=self.horizon,
            speed=float(self.config.get("speed", 0.02)),
            seed=int(demos.get("seed", 0)),
        )

    def mode_metrics(
        self, rollout: TensorDictBase, code_index: torch.Tensor, num_codes: int
    ) -> dict[str, Any]:
        return circle_mode_metrics(
            trajectory_positions(rollout),
            code_index,
            DEFAULT_CIRCLE_MODES,
            num_codes=num_codes,
            tolerance=float(self.config.get("tolerance", 0.5)),
        )

    def trajectories(self, rollout: TensorDictBase) -> dict[str, torch.Tensor]:
        return {
            "positions": trajectory_positions(rollout),
            "code_index": rollout.get("code_index")[:, 0],
        }

    def figures(
        self, trajectories: Mapping[str, torch.Tensor], *, out_dir: Path, label: str
    ) -> list[Path]:
        return [
            trajectory_figure(
                trajectories["positions"],
                trajectories["code_index"],
                Path(out_dir) / "trajectories.png",
                title=f"{label}: trajectories by code",
            )
        ]

    def compare_figure(
        self,
        *,
        expert: TensorDictBase,
        runs: Sequence[tuple[str, Mapping[str, torch.Tensor]]],
        out: Path,
        expert_per_mode: int = 10,
    ) -> Path:
        """The paper's Figure 2: expert trajectories by mode, then each run's by code."""
        panels: list[tuple] = [_expert_panel(expert, expert_per_mode)]
        for title, saved in runs:
            panels.append((title, saved["positions"], saved["code_index"]))
        return compare_figure(panels, out)


def _expert_panel(expert: TensorDictBase, per_mode: int) -> tuple:
    """Expert trajectories (``per_mode`` of each mode), coloured by their true mode."""
    if "episode" not in expert.keys():
        raise ValueError("compare_figure: the expert demos carry no 'episode' index")
    episodes, modes = expert.get("episode"), expert.get("mode")
    positions, labels = [], []
    for mode in modes.unique().tolist():
        for e in episodes[modes == mode].unique()[:per_mode].tolist():
            positions.append(expert[episodes == e].get("observation")[:, -2:])
            labels.append(mode)
    length = min(p.shape[0] for p in positions)
    pos = torch.stack([p[:length] for p in positions])
    return ("Expert", pos, torch.tensor(labels), "mode")

"""Figures, drawn without pyplot (no display; the global matplotlib backend is left alone).

- :func:`plot_trajectories`: 2-D trajectories on a matplotlib ``ax``, one colour per code.
- :func:`trajectory_figure`: a PNG of trajectories coloured by code.
- :func:`compare_figure`: one PNG, one panel per method, shared limits (the paper's Figure 2).
- :func:`new_figure`, :func:`save_figure`: a row of axes, and writing a figure as PNG.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

__all__ = ["compare_figure", "new_figure", "plot_trajectories", "save_figure", "trajectory_figure"]


def _check_trajectories(name: str, positions: torch.Tensor, code_index: torch.Tensor) -> None:
    if positions.ndim != 3 or positions.shape[-1] != 2:
        raise ValueError(
            f"{name}: positions must have shape [n_traj, T, 2], got {tuple(positions.shape)}"
        )
    code_index = torch.as_tensor(code_index)
    if code_index.shape != positions.shape[:1]:
        raise ValueError(
            f"{name}: code_index must have shape [{positions.shape[0]}], "
            f"got {tuple(code_index.shape)}"
        )


def plot_trajectories(
    ax: Any,
    positions: torch.Tensor,
    code_index: torch.Tensor,
    *,
    title: str = "",
    label: str = "code",
) -> Any:
    """Draw trajectories ``[n_traj, T, 2]`` on a matplotlib ``ax``, one colour per code.

    The legend reads ``f"{label} {k}"`` (``label="mode"`` for expert data coloured by mode).

    Example:
        >>> from matplotlib.figure import Figure
        >>> from infogail_trl.evaluation import trajectory_positions
        >>> from infogail_trl.experts import collect_circles_demos
        >>> demos = collect_circles_demos(episodes_per_mode=1, horizon=64)
        >>> ax = Figure().subplots()
        >>> pos, mode = trajectory_positions(demos), demos["mode"][:, 0]
        >>> _ = plot_trajectories(ax, pos, mode, title="Expert")
        >>> len(ax.lines)
        3
    """
    _check_trajectories("plot_trajectories", positions, code_index)
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    pts = positions.detach().cpu().numpy()
    codes = torch.as_tensor(code_index).cpu().long().tolist()
    labelled: set[int] = set()
    for traj, k in zip(pts, codes, strict=True):
        name = f"{label} {k}" if k not in labelled else None
        labelled.add(k)
        ax.plot(traj[:, 0], traj[:, 1], color=cmap(k % 10), alpha=0.6, linewidth=1.0, label=name)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if labelled:
        ax.legend(loc="upper right", fontsize="small")
    return ax


def new_figure(ncols: int, size: float = 4.0) -> tuple[Any, list[Any]]:
    """A matplotlib ``Figure`` with one row of ``ncols`` axes (no pyplot)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size * ncols, size), layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, list(axes)


def save_figure(fig: Any, path: Path | str) -> Path:
    """Write ``fig`` as a PNG at ``path`` (parent folders created); returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100)
    return path


def trajectory_figure(
    positions: torch.Tensor,
    code_index: torch.Tensor,
    path: Path | str,
    *,
    title: str = "",
    label: str = "code",
) -> Path:
    """Write a PNG of trajectories coloured by code; returns ``path``.

    Example:
        >>> import tempfile, pathlib
        >>> from infogail_trl.evaluation import trajectory_positions
        >>> from infogail_trl.experts import collect_circles_demos
        >>> demos = collect_circles_demos(episodes_per_mode=1, horizon=64)
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "expert.png"
        >>> pos, mode = trajectory_positions(demos), demos["mode"][:, 0]
        >>> trajectory_figure(pos, mode, out, title="Expert").stat().st_size > 0
        True
    """
    fig, (ax,) = new_figure(1)
    plot_trajectories(ax, positions, code_index, title=title, label=label)
    return save_figure(fig, path)


def compare_figure(
    panels: Sequence[
        tuple[str, torch.Tensor, torch.Tensor] | tuple[str, torch.Tensor, torch.Tensor, str]
    ],
    path: Path | str,
) -> Path:
    """One PNG, one panel per method (the paper's Figure 2), equal aspect, shared axis limits.

    ``panels``: ``(title, positions [n_traj, T, 2], code_index [n_traj])`` for each method, e.g.
    Expert (coloured by true mode), BC, GAIL, InfoGAIL (coloured by code); an optional fourth
    item is the legend label (default ``"code"``, e.g. ``"mode"`` for the expert).

    Example:
        >>> import tempfile, pathlib
        >>> from infogail_trl.evaluation import trajectory_positions
        >>> from infogail_trl.experts import collect_circles_demos
        >>> demos = collect_circles_demos(episodes_per_mode=1, horizon=64)
        >>> pos, mode = trajectory_positions(demos), demos["mode"][:, 0]
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "compare.png"
        >>> compare_figure([("Expert", pos, mode, "mode"), ("Copy", pos, mode)], out).exists()
        True
    """
    if len(panels) < 1:
        raise ValueError("compare_figure: at least one panel is needed")
    for i, panel in enumerate(panels):
        if len(panel) not in (3, 4):
            raise ValueError(
                f"compare_figure: panel {i} must be (title, positions, code_index[, label]), "
                f"got {len(panel)} items"
            )
        _check_trajectories(f"compare_figure: panel {i} ({panel[0]!r})", panel[1], panel[2])
    all_pts = torch.cat([panel[1].detach().cpu().reshape(-1, 2).float() for panel in panels])
    lo, hi = all_pts.min(0).values, all_pts.max(0).values
    mid, half = (lo + hi) / 2, float((hi - lo).max()) / 2 * 1.1 + 1e-3
    fig, axes = new_figure(len(panels))
    for ax, (title, pos, idx, *label) in zip(axes, panels, strict=True):
        plot_trajectories(ax, pos, idx, title=title, label=label[0] if label else "code")
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlim(float(mid[0]) - half, float(mid[0]) + half)
        ax.set_ylim(float(mid[1]) - half, float(mid[1]) + half)
    return save_figure(fig, path)

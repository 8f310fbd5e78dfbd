"""Figures of driving rollouts (the paper's Figures 3 and 4), PNG files drawn without pyplot.

Trajectories are the mapping a driving task keeps of its rollouts: ``"ego"`` ``[n, T, 8]`` (the
fields of :data:`~infogail_trl.envs.driving.EGO_FIELDS`; x and y are drawn), ``"code_index"``
``[n]`` and, optionally, ``"length"`` ``[n]`` (the rows of ``ego`` that belong to the rollout's
first episode; the rest is not drawn) and ``"crashed"`` ``[n]`` (the episode ended by a crash or
off the road: marked with a cross where it ended). Positions are highway-env's in metres: x along
the road, y growing downwards as in the frames, so every figure draws y downwards (the left lane
on top). Code ``k`` has matplotlib's ``tab10`` colour ``k``, as in
:func:`~infogail_trl.evaluation.plot_trajectories`.

- :func:`driving_trajectory_figure`: lateral vs longitudinal position by code, lanes drawn.
- :func:`training_progress_figure`: one such panel per training point, shared limits.
- :func:`interpolated_code_figure`: rollouts of codes between one-hots (``[0.5, 0.5]``) with the
  pure codes.
- :func:`driving_compare_figure`: the expert's demonstrations by mode, then each run's by code.
- :func:`frame_strip_figure`: a strip of frames per code; :func:`strip_frames` picks them.
- :class:`LaneLine`, :func:`road_lines`, :func:`straight_road_lines`, :func:`scenario_road_lines`:
  the lane markings drawn under the trajectories.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase

from infogail_trl.envs.gym_circles import DRIVING_GYM_IDS as GYM_IDS
from infogail_trl.evaluation.figures import new_figure, plot_trajectories, save_figure

__all__ = [
    "LaneLine",
    "driving_compare_figure",
    "driving_trajectory_figure",
    "frame_strip_figure",
    "interpolated_code_figure",
    "road_lines",
    "scenario_road_lines",
    "straight_road_lines",
    "strip_frames",
    "training_progress_figure",
]

_ROAD_COLOUR = "0.6"


class LaneLine(NamedTuple):
    """One lane marking: ``points`` ``[m, 2]`` (x, y in metres), drawn dashed when ``dashed``."""

    points: torch.Tensor
    dashed: bool = False


def straight_road_lines(
    *, lanes: int, lane_width: float = 4.0, start: float = 0.0, length: float = 10_000.0
) -> list[LaneLine]:
    """The markings of highway-env's straight road: lane ``i`` centred on ``y = i * lane_width``.

    Solid road edges, dashed lines between lanes (``RoadNetwork.straight_road_network``).

    Example:
        >>> [(float(line.points[0, 1]), line.dashed) for line in straight_road_lines(lanes=2)]
        [(-2.0, False), (2.0, True), (6.0, False)]
    """
    if int(lanes) < 1 or not lane_width > 0:
        raise ValueError(
            f"straight_road_lines: lanes >= 1 and lane_width > 0 are needed, got {lanes}, "
            f"{lane_width}"
        )
    lanes = int(lanes)
    return [
        LaneLine(
            torch.tensor([[start, y], [start + length, y]], dtype=torch.float32),
            dashed=0 < i < lanes,
        )
        for i, y in enumerate((i - 0.5) * lane_width for i in range(lanes + 1))
    ]


def road_lines(network: Any, *, step: float = 1.0) -> list[LaneLine]:
    """The lane markings of a highway-env ``RoadNetwork`` (each lane's ``line_types``).

    Straight lanes give their two ends, curved ones a point every ``step`` metres.

    Example:
        >>> from highway_env.road.road import RoadNetwork
        >>> lines = road_lines(RoadNetwork.straight_road_network(3, length=100.0))
        >>> [(float(line.points[0, 1]), line.dashed) for line in lines]
        [(-2.0, False), (2.0, True), (6.0, True), (10.0, False)]
    """
    from highway_env.road.lane import LineType, StraightLane

    if not step > 0:
        raise ValueError(f"road_lines: step must be > 0, got {step}")
    lines = []
    for lane in network.lanes_list():
        length = float(lane.length)
        count = 2 if isinstance(lane, StraightLane) else max(2, math.ceil(length / step) + 1)
        for side, kind in zip((-0.5, 0.5), lane.line_types, strict=True):
            if kind == LineType.NONE:
                continue
            points = [
                lane.position(s, side * lane.width_at(s)) for s in np.linspace(0, length, count)
            ]
            lines.append(
                LaneLine(
                    torch.as_tensor(np.array(points), dtype=torch.float32),
                    dashed=kind == LineType.STRIPED,
                )
            )
    return lines


def scenario_road_lines(
    scenario: str, *, config: Mapping[str, Any] | None = None, seed: int = 0
) -> list[LaneLine]:
    """The lane markings of a driving scenario's road (its env built once with ``config``).

    Example:
        >>> len(scenario_road_lines("turn"))  # two lanes: 3 markings on 3 road pieces
        9
    """
    import gymnasium as gym

    from infogail_trl.envs.driving import register_driving_envs

    if scenario not in GYM_IDS:
        raise ValueError(
            f"scenario_road_lines: unknown scenario {scenario!r}; known: {sorted(GYM_IDS)}"
        )
    register_driving_envs()
    env = gym.make(GYM_IDS[scenario], config=dict(config or {}))
    try:
        env.reset(seed=int(seed))
        return road_lines(env.unwrapped.road.network)
    finally:
        env.close()


# ---------------------------------------------------------------------- trajectories
class _Panel(NamedTuple):
    positions: torch.Tensor  # [n, T, 2], NaN past each rollout's length
    code_index: torch.Tensor  # [n] long
    ends: torch.Tensor  # [n_crashed, 2]
    end_codes: torch.Tensor  # [n_crashed]


def _shape(value: Any) -> tuple:
    return tuple(getattr(value, "shape", ()))


def _panel(name: str, trajectories: Mapping[str, torch.Tensor]) -> _Panel:
    """Check one trajectories mapping; the x, y positions to draw and where crashes ended."""
    if not isinstance(trajectories, Mapping):
        raise TypeError(f"{name}: trajectories must be a mapping, got {type(trajectories)}")
    missing = [key for key in ("ego", "code_index") if key not in trajectories]
    if missing:
        raise KeyError(f"{name}: trajectories lack {missing}; present: {sorted(trajectories)}")
    ego = torch.as_tensor(trajectories["ego"])
    from infogail_trl.envs.driving import EGO_DIM, EGO_FIELDS  # highway-env, on use

    if ego.ndim != 3 or ego.shape[0] < 1 or ego.shape[1] < 1 or ego.shape[-1] != EGO_DIM:
        raise ValueError(
            f"{name}: trajectories['ego'] must have shape [n >= 1, T >= 1, {EGO_DIM}] "
            f"({', '.join(EGO_FIELDS)}), got {tuple(ego.shape)}"
        )
    n, steps = ego.shape[:2]
    code_index = torch.as_tensor(trajectories["code_index"]).cpu()
    if code_index.shape != (n,) or code_index.is_floating_point():
        raise ValueError(
            f"{name}: trajectories['code_index'] must be integers of shape [{n}], got "
            f"{code_index.dtype} {tuple(code_index.shape)}"
        )
    length = trajectories.get("length")
    length = torch.full((n,), steps) if length is None else torch.as_tensor(length).cpu()
    if length.shape != (n,) or length.is_floating_point() or (length < 1).any():
        raise ValueError(
            f"{name}: trajectories['length'] must be integers >= 1 of shape [{n}], got "
            f"{length.dtype} {tuple(length.shape)} {length.tolist()[:8]}"
        )
    if (length > steps).any():
        raise ValueError(
            f"{name}: trajectories['length'] must be <= T = {steps} (ego rows), got "
            f"{int(length.max())}"
        )
    crashed = trajectories.get("crashed")
    crashed = torch.zeros(n, dtype=torch.bool) if crashed is None else torch.as_tensor(crashed)
    if crashed.shape != (n,):
        raise ValueError(
            f"{name}: trajectories['crashed'] must have shape [{n}], got {tuple(crashed.shape)}"
        )
    crashed = crashed.cpu().bool()
    xy = [EGO_FIELDS.index("x"), EGO_FIELDS.index("y")]
    positions = ego.detach().cpu()[..., xy].float().clone()
    positions[torch.arange(steps)[None, :] >= length[:, None]] = float("nan")
    last = positions[torch.arange(n), length - 1]
    return _Panel(positions, code_index.long(), last[crashed], code_index[crashed].long())


def _limits(panels: Sequence[_Panel], margin: float) -> tuple[float, float, float, float]:
    points = torch.cat([p.positions.reshape(-1, 2) for p in panels])
    points = points[torch.isfinite(points).all(-1)]
    if points.shape[0] == 0:
        raise ValueError("driving figures: no finite x, y position to draw")
    lo, hi = points.min(0).values - margin, points.max(0).values + margin
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _draw(
    ax: Any,
    panel: _Panel,
    *,
    title: str,
    label: str,
    road: Sequence[LaneLine],
    limits: tuple[float, float, float, float],
    equal_aspect: bool,
    legend: bool = True,
    names: Mapping[int, str] | None = None,
) -> None:
    """One panel: trajectories by code (:func:`plot_trajectories`), lanes, crash ends."""
    from matplotlib import colormaps

    plot_trajectories(ax, panel.positions, panel.code_index, title=title, label=label)
    for line in road:
        pts = torch.as_tensor(line.points).detach().cpu().numpy()
        ax.plot(pts[:, 0], pts[:, 1], color=_ROAD_COLOUR, lw=0.8, ls="--" if line.dashed else "-")
    if panel.ends.shape[0]:
        cmap = colormaps["tab10"]
        ax.scatter(
            panel.ends[:, 0].numpy(),
            panel.ends[:, 1].numpy(),
            marker="X",
            s=45,
            c=[cmap(k % 10) for k in panel.end_codes.tolist()],
            edgecolors="black",
            linewidths=0.6,
            zorder=3,
            label="crash / off road",
        )
    x0, x1, y0, y1 = limits
    ax.set_aspect("equal" if equal_aspect else "auto", adjustable="box")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y1, y0)  # y grows downwards, as in the frames
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    handles, labels = ax.get_legend_handles_labels()
    if ax.get_legend() is not None:
        ax.get_legend().remove()
    if legend and handles:
        labels = [(names or {}).get(text, text) for text in labels]
        ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")


def _figure(panels: int, panel_size: tuple[float, float]) -> tuple[Any, list[Any]]:
    width, height = (float(v) for v in panel_size)
    if not (width > 0 and height > 0):
        raise ValueError(f"driving figures: panel_size must be positive, got {panel_size}")
    fig, axes = new_figure(panels)
    fig.set_size_inches(width * panels, height)
    return fig, axes


def driving_trajectory_figure(
    trajectories: Mapping[str, torch.Tensor],
    *,
    out: Path | str,
    title: str = "",
    road: Sequence[LaneLine] = (),
    equal_aspect: bool = False,
    panel_size: tuple[float, float] = (7.0, 3.0),
    margin: float = 3.0,
) -> Path:
    """A PNG of each rollout's y against x, coloured by code (the paper's Figs. 3-4 panels).

    Args:
        trajectories: ``"ego"`` ``[n, T, 8]``, ``"code_index"`` ``[n]``, optionally
            ``"length"`` and ``"crashed"`` ``[n]`` (see the module's docstring).
        out: the PNG's path (``panel_size`` inches at 100 dpi).
        title: the panel's title.
        road: lane markings drawn under the trajectories (:func:`scenario_road_lines`).
        equal_aspect: metres alike on both axes (turn), or stretched across (pass).
        margin: metres of road shown around the trajectories.

    Example:
        >>> import tempfile, pathlib, torch
        >>> ego = torch.zeros(2, 30, 8)
        >>> ego[..., 0] = torch.linspace(20, 300, 30)
        >>> ego[0, :, 1], ego[1, :, 1] = 4 - 4 * torch.linspace(0, 3.1, 30).sin(), 4.0
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "pass.png"
        >>> traj = {"ego": ego, "code_index": torch.tensor([0, 1]),
        ...         "crashed": torch.tensor([False, True]), "length": torch.tensor([30, 12])}
        >>> driving_trajectory_figure(traj, out=out, road=straight_road_lines(lanes=3)).exists()
        True
    """
    panel = _panel("driving_trajectory_figure", trajectories)
    fig, (ax,) = _figure(1, panel_size)
    limits = _limits([panel], margin)
    _draw(ax, panel, title=title, label="code", road=road, limits=limits, equal_aspect=equal_aspect)
    return save_figure(fig, out)


def training_progress_figure(
    stages: Sequence[tuple[str, Mapping[str, torch.Tensor]]],
    *,
    out: Path | str,
    road: Sequence[LaneLine] = (),
    equal_aspect: bool = False,
    panel_size: tuple[float, float] = (5.0, 3.0),
    margin: float = 3.0,
) -> Path:
    """One panel per training point (``(name, trajectories)``, e.g. ``"BC init"``, ``"iter 50"``).

    Panels share their limits; titles add the crashed count where ``"crashed"`` is kept; the
    legend is on the last panel. Options as :func:`driving_trajectory_figure`.

    Example:
        >>> import tempfile, pathlib, torch
        >>> ego = torch.zeros(2, 10, 8)
        >>> ego[..., 0] = torch.linspace(20, 100, 10)
        >>> traj = {"ego": ego, "code_index": torch.tensor([0, 1])}
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "progress.png"
        >>> training_progress_figure([("BC init", traj), ("iter 50", traj)], out=out).exists()
        True
    """
    if len(stages) < 1:
        raise ValueError("training_progress_figure: at least one (name, trajectories) is needed")
    panels = []
    for i, stage in enumerate(stages):
        if len(stage) != 2:
            raise ValueError(
                f"training_progress_figure: stage {i} must be (name, trajectories), got "
                f"{len(stage)} items"
            )
        panels.append(_panel(f"training_progress_figure: stage {i} ({stage[0]!r})", stage[1]))
    limits = _limits(panels, margin)
    fig, axes = _figure(len(panels), panel_size)
    for i, (ax, (name, traj), panel) in enumerate(zip(axes, stages, panels, strict=True)):
        title = str(name)
        if "crashed" in traj:
            title += f" ({panel.ends.shape[0]}/{panel.code_index.shape[0]} crashed)"
        _draw(
            ax,
            panel,
            title=title,
            label="code",
            road=road,
            limits=limits,
            equal_aspect=equal_aspect,
            legend=i == len(panels) - 1,
        )
    return save_figure(fig, out)


def _code_text(code: torch.Tensor) -> str:
    return "[" + ", ".join(f"{v:g}" for v in code.tolist()) + "]"


def interpolated_code_figure(
    trajectories: Mapping[str, torch.Tensor],
    *,
    codes: torch.Tensor,
    out: Path | str,
    title: str = "",
    road: Sequence[LaneLine] = (),
    equal_aspect: bool = False,
    panel_size: tuple[float, float] = (7.0, 3.0),
    margin: float = 3.0,
) -> Path:
    """Rollouts of pure codes and of codes between them (``[0.5, 0.5]``) in one panel.

    ``trajectories["code_index"]`` is the row of ``codes`` ``[n_codes, dim]`` each rollout ran
    (as :func:`~infogail_trl.evaluation.rollout_codes` writes it, e.g. with
    ``codes=[[1, 0], [0, 1], [0.5, 0.5]]``). A one-hot code ``e_k`` has the colour of code ``k``
    of the other figures; the others follow (``tab10`` colour ``dim``, ``dim + 1``, ...). The
    legend names each code by its value. Options as :func:`driving_trajectory_figure`.

    Example:
        >>> import tempfile, pathlib, torch
        >>> ego = torch.zeros(3, 10, 8)
        >>> ego[..., 0] = torch.linspace(20, 100, 10)
        >>> ego[:, :, 1] = torch.tensor([0.0, 8.0, 4.0])[:, None]
        >>> traj = {"ego": ego, "code_index": torch.tensor([0, 1, 2])}
        >>> codes = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "interpolated.png"
        >>> interpolated_code_figure(traj, codes=codes, out=out).exists()
        True
    """
    panel = _panel("interpolated_code_figure", trajectories)
    codes = torch.as_tensor(codes, dtype=torch.float32).detach().cpu()
    if codes.ndim != 2 or codes.shape[0] < 1:
        raise ValueError(
            f"interpolated_code_figure: codes must have shape [n_codes, dim], got "
            f"{tuple(codes.shape)}"
        )
    index = panel.code_index
    if ((index < 0) | (index >= codes.shape[0])).any():
        raise ValueError(
            f"interpolated_code_figure: trajectories['code_index'] must index the {codes.shape[0]} "
            f"rows of codes, got values in [{int(index.min())}, {int(index.max())}]"
        )
    one_hot = ((codes == 0) | (codes == 1)).all(-1) & (codes.sum(-1) == 1)
    colour = torch.empty(codes.shape[0], dtype=torch.long)
    colour[one_hot] = codes[one_hot].argmax(-1)
    colour[~one_hot] = codes.shape[1] + torch.arange(int((~one_hot).sum()))
    if colour.unique().numel() != colour.numel():
        raise ValueError(f"interpolated_code_figure: codes repeat a one-hot code: {codes.tolist()}")
    names = {
        f"code {int(c)}": f"code {_code_text(code)}" for c, code in zip(colour, codes, strict=True)
    }
    recoloured = _Panel(panel.positions, colour[index], panel.ends, colour[panel.end_codes])
    fig, (ax,) = _figure(1, panel_size)
    _draw(
        ax,
        recoloured,
        title=title,
        label="code",
        road=road,
        limits=_limits([panel], margin),
        equal_aspect=equal_aspect,
        names=names,
    )
    return save_figure(fig, out)


def _expert_trajectories(expert: TensorDictBase, per_mode: int) -> dict[str, torch.Tensor]:
    """``per_mode`` demonstrations of each mode as trajectories (``code_index``: the mode).

    ``expert``: steps ``[N]`` with ``"episode"`` (as loaded by
    :func:`~infogail_trl.data.load_demos`), or episodes ``[n_ep, T]``; ``"ego"`` and ``"mode"``.
    """
    missing = [key for key in ("ego", "mode") if key not in expert.keys()]
    if missing:
        raise KeyError(
            f"driving_compare_figure: the expert demos lack {missing}; present: "
            f"{sorted(str(k) for k in expert.keys())}"
        )
    expert = expert.select("ego", "mode", *(["episode"] if "episode" in expert.keys() else []))
    if expert.batch_dims == 2:
        episodes = [expert[i] for i in range(expert.shape[0])]
    elif expert.batch_dims == 1 and "episode" in expert.keys():
        index = expert.get("episode")
        episodes = [expert[index == e] for e in index.unique().tolist()]
    else:
        raise ValueError(
            "driving_compare_figure: the expert demos must be steps [N] with an 'episode' index "
            f"or episodes [n_ep, T], got batch {tuple(expert.shape)} and keys "
            f"{sorted(str(k) for k in expert.keys())}"
        )
    chosen: dict[int, list[torch.Tensor]] = {}
    for episode in episodes:
        mode = int(episode.get("mode")[0])
        if len(chosen.setdefault(mode, [])) < per_mode:
            chosen[mode].append(episode.get("ego"))
    if not chosen:
        raise ValueError("driving_compare_figure: the expert demos hold no episode")
    egos = [ego for mode in sorted(chosen) for ego in chosen[mode]]
    modes = [mode for mode in sorted(chosen) for _ in chosen[mode]]
    steps = max(ego.shape[0] for ego in egos)
    padded = torch.zeros(len(egos), steps, egos[0].shape[-1])
    for i, ego in enumerate(egos):
        padded[i, : ego.shape[0]] = ego.float()
    return {
        "ego": padded,
        "code_index": torch.tensor(modes),
        "length": torch.tensor([ego.shape[0] for ego in egos]),
    }


def driving_compare_figure(
    expert: TensorDictBase,
    runs: Sequence[tuple[str, Mapping[str, torch.Tensor]]],
    *,
    out: Path | str,
    expert_per_mode: int = 10,
    road: Sequence[LaneLine] = (),
    equal_aspect: bool = False,
    panel_size: tuple[float, float] = (5.0, 3.0),
    margin: float = 3.0,
) -> Path:
    """The expert's demonstrations by mode, then each run's rollouts by code, shared limits.

    The driving form of :func:`~infogail_trl.evaluation.compare_figure`: ``expert`` holds
    ``"ego"`` and ``"mode"`` (steps ``[N]`` with ``"episode"``, or episodes ``[n_ep, T]``), of
    which ``expert_per_mode`` episodes per mode are drawn; ``runs`` are ``(title,
    trajectories)``. Options as :func:`driving_trajectory_figure`.

    Example:
        >>> import tempfile, pathlib, torch
        >>> from tensordict import TensorDict
        >>> ego = torch.zeros(2, 10, 8)
        >>> ego[..., 0] = torch.linspace(20, 100, 10)
        >>> ego[:, :, 1] = torch.tensor([0.0, 8.0])[:, None]
        >>> mode = torch.tensor([[0], [1]]).expand(2, 10)
        >>> demos = TensorDict({"ego": ego, "mode": mode}, batch_size=[2, 10])
        >>> run = {"ego": ego, "code_index": torch.tensor([1, 0])}
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "compare.png"
        >>> driving_compare_figure(demos, [("InfoGAIL", run)], out=out).exists()
        True
    """
    if int(expert_per_mode) < 1:
        raise ValueError(
            f"driving_compare_figure: expert_per_mode must be >= 1, got {expert_per_mode}"
        )
    titled = [("Expert", _expert_trajectories(expert, int(expert_per_mode)), "mode")]
    for i, run in enumerate(runs):
        if len(run) != 2:
            raise ValueError(
                f"driving_compare_figure: run {i} must be (title, trajectories), got "
                f"{len(run)} items"
            )
        titled.append((str(run[0]), run[1], "code"))
    panels = [_panel(f"driving_compare_figure: panel {title!r}", t) for title, t, _ in titled]
    limits = _limits(panels, margin)
    fig, axes = _figure(len(panels), panel_size)
    for ax, (title, _, label), panel in zip(axes, titled, panels, strict=True):
        _draw(
            ax,
            panel,
            title=title,
            label=label,
            road=road,
            limits=limits,
            equal_aspect=equal_aspect,
        )
    return save_figure(fig, out)


# ---------------------------------------------------------------------- frames
def strip_frames(
    pixels: torch.Tensor,
    code_index: torch.Tensor,
    *,
    k: int,
    length: torch.Tensor | None = None,
) -> torch.Tensor:
    """``k`` evenly spaced frames of the first rollout of each code: ``[n_codes, k, 3, H, W]``.

    ``pixels`` ``[n, T, 3, H, W]`` uint8 and ``code_index`` ``[n]`` of the rollouts (codes
    ``0 .. n_codes - 1``, each present); ``length`` ``[n]``: steps of each rollout's first
    episode (default ``T``), the frames are taken within it.

    Example:
        >>> import torch
        >>> steps = torch.arange(4 * 9, dtype=torch.uint8).view(4, 9, 1, 1, 1)
        >>> pixels = steps.expand(4, 9, 3, 2, 2)
        >>> strip = strip_frames(pixels, torch.tensor([1, 1, 0, 0]), k=3)
        >>> strip.shape, strip[:, :, 0, 0, 0].tolist()
        (torch.Size([2, 3, 3, 2, 2]), [[18, 22, 26], [0, 4, 8]])
    """
    pixels = torch.as_tensor(pixels)
    if pixels.ndim != 5 or pixels.shape[2] != 3 or pixels.dtype != torch.uint8:
        raise ValueError(
            f"strip_frames: pixels must be uint8 [n, T, 3, H, W], got {pixels.dtype} "
            f"{tuple(pixels.shape)}"
        )
    n, steps = pixels.shape[:2]
    code_index = torch.as_tensor(code_index).cpu().long()
    if code_index.shape != (n,):
        raise ValueError(
            f"strip_frames: code_index must have shape [{n}], got {tuple(code_index.shape)}"
        )
    length = torch.full((n,), steps) if length is None else torch.as_tensor(length).cpu().long()
    if length.shape != (n,) or (length < 1).any() or (length > steps).any():
        raise ValueError(
            f"strip_frames: length must have shape [{n}] with values in [1, {steps}], got "
            f"{tuple(length.shape)} {length.tolist()[:8]}"
        )
    if int(k) < 1:
        raise ValueError(f"strip_frames: k must be >= 1, got {k}")
    num_codes = int(code_index.max()) + 1
    strips = []
    for code in range(num_codes):
        rows = (code_index == code).nonzero()
        if rows.numel() == 0:
            raise ValueError(f"strip_frames: no rollout has code {code} of 0..{num_codes - 1}")
        row = int(rows[0])
        steps_taken = torch.linspace(0, int(length[row]) - 1, int(k)).round().long()
        strips.append(pixels[row, steps_taken])
    return torch.stack(strips)


def frame_strip_figure(
    frames: torch.Tensor,
    *,
    out: Path | str,
    labels: Sequence[str] | None = None,
    padding: int = 4,
) -> Path:
    """A PNG of one row per code: its label, then its ``k`` frames left to right in time.

    ``frames``: uint8 ``[n_codes, k, 3, H, W]`` (e.g. :func:`strip_frames`); each row is framed
    in its code's colour (``tab10``, as the trajectory figures), its label (default
    ``"code i"``) written on its left. The PNG holds the frames at their own size:
    ``n_codes * (H + padding) + padding`` pixels high, ``k * (W + padding) + padding`` wide
    after the labels' column.

    Example:
        >>> import tempfile, pathlib, torch
        >>> from torchvision.io import decode_png, read_file
        >>> frames = torch.full((2, 3, 3, 20, 40), 128, dtype=torch.uint8)
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "strip.png"
        >>> path = frame_strip_figure(frames, out=out, labels=["left", "right"])
        >>> image = decode_png(read_file(str(path)))
        >>> image.shape[:2], bool((image[:, 4:24, -44:-4] == 128).all())
        (torch.Size([3, 52]), True)
    """
    from matplotlib import colormaps
    from PIL import ImageFont
    from torchvision.io import write_png
    from torchvision.utils import draw_bounding_boxes, make_grid

    frames = torch.as_tensor(frames)
    if frames.ndim != 5 or frames.shape[2] != 3 or frames.dtype != torch.uint8:
        raise ValueError(
            f"frame_strip_figure: frames must be uint8 [n_codes, k, 3, H, W], got "
            f"{frames.dtype} {tuple(frames.shape)}"
        )
    n, k, _, height, width = frames.shape
    if n < 1 or k < 1:
        raise ValueError(f"frame_strip_figure: no frame to draw in {tuple(frames.shape)}")
    labels = [f"code {i}" for i in range(n)] if labels is None else [str(t) for t in labels]
    if len(labels) != n:
        raise ValueError(f"frame_strip_figure: {n} codes need {n} labels, got {len(labels)}")
    if int(padding) < 2:
        raise ValueError(f"frame_strip_figure: padding must be >= 2 (the frame), got {padding}")
    pad = int(padding)
    frames = frames.detach().cpu().reshape(n * k, 3, height, width)
    grid = make_grid(frames, nrow=k, padding=pad, pad_value=255)
    # the label column: as wide as the longest label in the font the labels are drawn with
    font = ImageFont.load_default()
    text = max(int(font.getbbox(label)[2]) for label in labels)
    column = torch.full((3, grid.shape[1], text + 2 * (pad // 2 + 2)), 255, dtype=torch.uint8)
    grid = torch.cat([column, grid], dim=-1)
    # a box around row i, its line in the padding next to the row
    top = torch.arange(n) * (height + pad) + pad // 2
    boxes = torch.stack(
        [
            torch.full((n,), pad // 2),
            top,
            torch.full((n,), grid.shape[-1] - 1 - pad // 2),
            top + height + pad - 1,
        ],
        dim=-1,
    )
    cmap = colormaps["tab10"]
    colours = [tuple(int(round(255 * c)) for c in cmap(i % 10)[:3]) for i in range(n)]
    grid = draw_bounding_boxes(grid, boxes, labels=labels, colors=colours, width=pad // 2)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_png(grid, str(out))
    return out

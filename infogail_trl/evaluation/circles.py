"""The circles task's metrics: a circle fitted to each rollout, matched to the expert circles.

Used by :class:`~infogail_trl.tasks.circles.CirclesTask` (the generic parts live in
:mod:`~infogail_trl.evaluation.matching` and :mod:`~infogail_trl.evaluation.rollouts`).

- :func:`trajectory_positions`: the (x, y) path of circles rollouts or demos.
- :func:`fit_circle`: algebraic least-squares circle, never NaN.
- :func:`circle_mode_metrics`: each trajectory assigned to the nearest expert circle (or none);
  modes reproduced, code consistency, circle-fit error.
- :func:`evaluate_circles`: posterior accuracy, per-code rollouts and circle metrics as one dict.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from infogail_trl.evaluation.evaluate import evaluate_codes
from infogail_trl.evaluation.matching import CodePredictor, check_code_index, code_mode_metrics
from infogail_trl.experts.circles import DEFAULT_CIRCLE_MODES, CircleMode
from infogail_trl.transforms.latent_code import LatentCode

__all__ = [
    "DEGENERATE_RADIUS",
    "circle_mode_metrics",
    "evaluate_circles",
    "fit_circle",
    "trajectory_positions",
]

#: Radius returned by :func:`fit_circle` for collinear (or coincident) points: a straight line
#: is a circle of infinite radius; a large finite number keeps downstream arithmetic NaN-free.
DEGENERATE_RADIUS = 1.0e6


def trajectory_positions(
    td: TensorDictBase, *, observation_key: str = "observation"
) -> torch.Tensor:
    """Positions ``[n, T + 1, 2]`` of circles rollouts or demos ``[n, T]``: start, then each step.

    The position is the last (x, y) pair of the observation, as in
    :class:`~infogail_trl.envs.CirclesEnv`.

    Example:
        >>> from infogail_trl.experts import collect_circles_demos
        >>> trajectory_positions(collect_circles_demos(episodes_per_mode=1, horizon=16)).shape
        torch.Size([3, 17, 2])
    """
    if td.ndim != 2:
        raise ValueError(
            f"trajectory_positions: expected a [n, T] tensordict, got batch {tuple(td.batch_size)}"
        )
    for key in (observation_key, ("next", observation_key)):
        if key not in td.keys(True):
            raise KeyError(f"trajectory_positions: missing {key!r}")
    obs, nxt = td.get(observation_key), td.get(("next", observation_key))
    if obs.shape[-1] < 2 or obs.shape[-1] % 2:
        raise ValueError(
            f"trajectory_positions: {observation_key!r} must hold (x, y) pairs, "
            f"got shape {tuple(obs.shape)}"
        )
    return torch.cat([obs[:, :1, -2:], nxt[..., -2:]], dim=1)


def fit_circle(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Algebraic (Kasa) least-squares circle through ``points`` ``[..., T, 2]``.

    Returns ``(centre [..., 2], radius [...], rms radial residual [...])``. Collinear or
    coincident points (a straight line, a circle of infinite radius) give radius
    :data:`DEGENERATE_RADIUS`, a centre that far along the line's normal, and the rms distance to
    the line as residual; never NaN.

    Example:
        >>> import math, torch
        >>> t = torch.linspace(0, 2 * math.pi, 50)
        >>> pts = torch.stack([1 + 0.5 * t.cos(), -2 + 0.5 * t.sin()], -1)
        >>> c, r, res = fit_circle(pts)
        >>> [round(v, 4) for v in c.tolist()], round(r.item(), 4), res.item() < 1e-5
        ([1.0, -2.0], 0.5, True)
    """
    if points.ndim < 2 or points.shape[-1] != 2 or points.shape[-2] < 1:
        raise ValueError(
            f"fit_circle: points must have shape [..., T, 2], got {tuple(points.shape)}"
        )
    if not torch.isfinite(points).all():
        raise ValueError("fit_circle: points must be finite")
    dtype = points.dtype if points.is_floating_point() else torch.float32
    p = points.to(torch.float64)
    mean = p.mean(-2)
    uv = p - mean[..., None, :]
    u, v = uv[..., 0], uv[..., 1]
    suu, svv, suv = (u * u).mean(-1), (v * v).mean(-1), (u * v).mean(-1)
    b1 = 0.5 * (u.pow(3) + u * v * v).mean(-1)
    b2 = 0.5 * (v.pow(3) + v * u * u).mean(-1)
    det = suu * svv - suv * suv
    trace = suu + svv
    degenerate = det <= 1e-10 * trace * trace + 1e-300
    safe_det = torch.where(degenerate, torch.ones_like(det), det)
    uc = (b1 * svv - b2 * suv) / safe_det
    vc = (b2 * suu - b1 * suv) / safe_det
    centre = mean + torch.stack([uc, vc], -1)
    radius = (uc * uc + vc * vc + trace).clamp_min(0).sqrt()
    # Degenerate: the far centre along the normal of the best-fit line (smallest eigenvector).
    scatter = torch.stack([torch.stack([suu, suv], -1), torch.stack([suv, svv], -1)], -2)
    _, vecs = torch.linalg.eigh(scatter)
    normal = vecs[..., :, 0]
    far = mean + DEGENERATE_RADIUS * normal
    centre = torch.where(degenerate[..., None], far, centre)
    radius = torch.where(degenerate, torch.full_like(radius, DEGENERATE_RADIUS), radius)
    line_residual = (uv * normal[..., None, :]).sum(-1).pow(2).mean(-1).sqrt()
    circle_residual = ((p - centre[..., None, :]).norm(dim=-1) - radius[..., None]).pow(2)
    residual = torch.where(degenerate, line_residual, circle_residual.mean(-1).sqrt())
    return centre.to(dtype), radius.to(dtype), residual.to(dtype)


def _mode_tensors(modes: Sequence[CircleMode]) -> tuple[torch.Tensor, torch.Tensor]:
    if len(modes) < 1:
        raise ValueError("circle_mode_metrics: at least one expert mode is needed")
    for m in modes:
        if not isinstance(m, CircleMode) or m.radius <= 0:
            raise ValueError(f"circle_mode_metrics: bad mode {m!r} (a CircleMode with radius > 0)")
    centres = torch.tensor([[0.0, m.centre_y] for m in modes], dtype=torch.float64)
    radii = torch.tensor([m.radius for m in modes], dtype=torch.float64)
    return centres, radii


def circle_mode_metrics(
    positions: torch.Tensor,
    code_index: torch.Tensor,
    modes: Sequence[CircleMode] = DEFAULT_CIRCLE_MODES,
    *,
    num_codes: int,
    tolerance: float = 0.5,
    skip: int = 0,
) -> dict[str, Any]:
    """Which expert circle each trajectory follows, and how consistently each code picks one.

    A circle is fitted to each trajectory (after ``skip`` start-up steps) and assigned to the
    expert mode of least relative error ``(|c - c_m| + |r - r_m|) / r_m``, or to none (-1) if that
    error exceeds ``tolerance``. Codes are matched one-to-one to modes by
    :func:`~scipy.optimize.linear_sum_assignment` on the code x mode count matrix.

    Args:
        positions: ``[n_traj, T, 2]`` trajectories.
        code_index: ``[n_traj]`` the code each trajectory ran (``[n_traj, T]`` constant in time
            is accepted, as :func:`~infogail_trl.evaluation.rollout_codes` writes it).
        modes: the expert circles.
        num_codes: number of codes (``code_index`` lies in ``[0, num_codes)``).
        tolerance: largest relative error for a trajectory to count as following a mode.
        skip: leading steps left out of the circle fit.

    Returns:
        A JSON-serialisable dict:
        ``code_consistency`` (mean over codes with trajectories of the share of its trajectories
        that follow its matched mode), ``modes_reproduced`` (modes matched by a code with share >
        0.5), ``circle_fit_error`` (mean over trajectories of the mean distance of its points to
        its assigned expert circle, or to the nearest one if none), ``code_to_mode`` (-1:
        unmatched), ``code_share``, ``code_counts`` (codes x modes), ``none_share``,
        ``trajectory_mode``, ``num_modes``, ``mode_names``.

    Example:
        >>> from infogail_trl.experts import collect_circles_demos
        >>> demos = collect_circles_demos(episodes_per_mode=2, horizon=128)
        >>> m = circle_mode_metrics(trajectory_positions(demos), demos["mode"][:, 0], num_codes=3)
        >>> m["modes_reproduced"], m["code_consistency"], m["code_to_mode"]
        (3, 1.0, [0, 1, 2])
    """
    if positions.ndim != 3 or positions.shape[-1] != 2:
        raise ValueError(
            f"circle_mode_metrics: positions must have shape [n_traj, T, 2], "
            f"got {tuple(positions.shape)}"
        )
    n, t = positions.shape[:2]
    if n < 1:
        raise ValueError("circle_mode_metrics: no trajectories")
    if not 0 <= skip <= t - 3:
        raise ValueError(
            f"circle_mode_metrics: skip must lie in [0, T - 3] = [0, {t - 3}] (a circle needs 3 "
            f"points), got {skip}"
        )
    if tolerance <= 0:
        raise ValueError(f"circle_mode_metrics: tolerance must be > 0, got {tolerance}")
    code_index = check_code_index("circle_mode_metrics", code_index, n=n, num_codes=num_codes)
    centres, radii = _mode_tensors(modes)
    pts = positions.detach().cpu().to(torch.float64)
    centre, radius, _ = fit_circle(pts[:, skip:])
    error = ((centre[:, None] - centres).norm(dim=-1) + (radius[:, None] - radii).abs()) / radii
    best_error, best = error.min(-1)
    assigned = torch.where(best_error <= tolerance, best, torch.full_like(best, -1))

    # Distance of each point to each expert circle, averaged over the trajectory.
    dist = ((pts[:, :, None] - centres).norm(dim=-1) - radii).abs().mean(1)  # [n, modes]
    reference = torch.where(assigned >= 0, assigned, dist.argmin(-1))
    fit_error = dist.gather(1, reference[:, None]).mean()

    m = code_mode_metrics(assigned, code_index, num_codes=int(num_codes), num_modes=len(modes))
    first = ("code_consistency", "modes_reproduced", "num_modes")
    return {
        **{k: m[k] for k in first},
        "circle_fit_error": float(fit_error),
        **{k: v for k, v in m.items() if k not in first},
        "mode_names": [mode.name for mode in modes],
    }


def evaluate_circles(
    *,
    policy: Callable[[TensorDictBase], TensorDictBase],
    posterior: CodePredictor | None,
    env_factory: Callable[[int], EnvBase],
    latent: LatentCode,
    expert: TensorDictBase,
    modes: Sequence[CircleMode] = DEFAULT_CIRCLE_MODES,
    codes: torch.Tensor | None = None,
    episodes_per_code: int = 10,
    steps: int = 128,
    seed: int = 0,
    deterministic: bool = True,
    tolerance: float = 0.5,
    return_positions: bool = False,
) -> dict[str, Any]:
    """All circles metrics of a trained policy (and posterior) as a JSON-serialisable dict.

    Keys: ``posterior_accuracy`` (None without a posterior, e.g. BC), ``posterior_code_to_mode``,
    ``modes_reproduced``, ``code_consistency``, ``circle_fit_error``, ``code_to_mode`` and the rest
    of :func:`circle_mode_metrics`, plus the evaluation settings. Codes: one-hot of each value
    for a discrete latent; for a continuous latent pass ``codes`` ``[num_codes, dim]``.
    ``return_positions=True`` adds ``"positions"`` and ``"code_index"`` tensors (for figures; not
    JSON-serialisable).

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from infogail_trl.envs import CirclesEnv
        >>> from infogail_trl.experts import collect_circles_demos
        >>> from infogail_trl.modules import make_policy, make_posterior
        >>> from infogail_trl.transforms import LatentCode
        >>> latent = LatentCode(3)
        >>> factory = lambda n: TransformedEnv(CirclesEnv(batch_size=n, horizon=32), latent)
        >>> m = evaluate_circles(
        ...     policy=make_policy(observation_dim=10, action_dim=2, latent_dim=3),
        ...     posterior=make_posterior(observation_dim=10, action_dim=2, latent_dim=3),
        ...     env_factory=factory, latent=latent,
        ...     expert=collect_circles_demos(episodes_per_mode=1, horizon=32),
        ...     episodes_per_code=2, steps=32)
        >>> sorted(k for k in m if k in ("posterior_accuracy", "modes_reproduced",
        ...                               "code_consistency"))
        ['code_consistency', 'modes_reproduced', 'posterior_accuracy']
    """
    metrics = evaluate_codes(
        policy=policy,
        posterior=posterior,
        env_factory=env_factory,
        latent=latent,
        expert=expert,
        mode_metrics=lambda td, code_index, num_codes: circle_mode_metrics(
            trajectory_positions(td), code_index, modes, num_codes=num_codes, tolerance=tolerance
        ),
        codes=codes,
        episodes_per_code=episodes_per_code,
        steps=steps,
        seed=seed,
        deterministic=deterministic,
        return_rollout=return_positions,
    )
    if return_positions:
        rollout = metrics.pop("rollout")
        metrics["positions"] = trajectory_positions(rollout)
        metrics["code_index"] = rollout.get("code_index")[:, 0]
    return metrics

"""Evaluation of InfoGAIL on the three-circles task: posterior accuracy, per-code rollouts, circle
metrics, figures (the paper's Figure 2) and the run report.

Codes are not identifiable: InfoGAIL may learn code 2 for the expert's mode 0. Every metric here
therefore first matches codes to modes one-to-one (Hungarian matching,
:func:`scipy.optimize.linear_sum_assignment`) and scores under the best matching, as the paper's
Table 1 does.

- :func:`posterior_accuracy`: Q(c|s,a)'s predicted code on expert (s, a) pairs against the true
  ``mode`` labels.
- :func:`rollout_codes`: policy rollouts with one fixed code per environment.
- :func:`fit_circle` and :func:`circle_mode_metrics`: a circle fitted to each rollout, assigned
  to the nearest expert mode (or none); modes reproduced, per-code consistency, circle-fit error.
- :func:`evaluate_circles`: all of the above as one JSON-serialisable dict.
- :func:`plot_trajectories`, :func:`trajectory_figure`, :func:`compare_figure`: PNG figures,
  drawn without pyplot (no display, the global matplotlib backend is left alone).
- :func:`write_report`: ``report.md`` and ``metrics.json`` in a run folder.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl._atomic import atomic_write_text
from infogail_trl.experts.circles import DEFAULT_CIRCLE_MODES, CircleMode
from infogail_trl.transforms.latent_code import LatentCode

__all__ = [
    "DEGENERATE_RADIUS",
    "REQUIRED_METRICS",
    "CodePredictor",
    "circle_mode_metrics",
    "compare_figure",
    "evaluate_circles",
    "fit_circle",
    "plot_trajectories",
    "posterior_accuracy",
    "rollout_codes",
    "trajectory_figure",
    "trajectory_positions",
    "write_report",
]

#: Radius returned by :func:`fit_circle` for collinear (or coincident) points: a straight line
#: is a circle of infinite radius; a large finite number keeps downstream arithmetic NaN-free.
DEGENERATE_RADIUS = 1.0e6

#: Keys every ``metrics.json`` written by :func:`write_report` must hold (issue 2, item 9).
REQUIRED_METRICS = ("posterior_accuracy", "modes_reproduced", "code_consistency")

_PREDICT_CHUNK = 65536


@runtime_checkable
class CodePredictor(Protocol):
    """Anything with ``predict(td) -> code index [...]``, e.g. a
    :class:`~infogail_trl.modules.Posterior`."""

    def predict(self, tensordict: TensorDictBase) -> torch.Tensor: ...


# --------------------------------------------------------------------------------------------
# Matching codes to modes
# --------------------------------------------------------------------------------------------


def _match(counts: np.ndarray) -> list[int]:
    """One-to-one code -> mode matching maximising matched counts; -1 for unmatched codes."""
    code_to_mode = [-1] * counts.shape[0]
    if counts.size == 0:
        return code_to_mode
    rows, cols = linear_sum_assignment(counts, maximize=True)
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        code_to_mode[r] = int(c)
    return code_to_mode


def _as_labels(name: str, value: torch.Tensor) -> torch.Tensor:
    if value.is_floating_point() or value.is_complex() or value.dtype == torch.bool:
        if value.is_floating_point() and torch.equal(value, value.round()):
            return value.long()
        raise ValueError(f"{name}: expected integer labels, got dtype {value.dtype}")
    value = value.long()
    if value.numel() and value.min() < 0:
        raise ValueError(f"{name}: labels must be >= 0, got a minimum of {int(value.min())}")
    return value


def posterior_accuracy(
    posterior: CodePredictor,
    expert: TensorDictBase,
    *,
    mode_key: str = "mode",
    num_codes: int | None = None,
) -> tuple[float, list[int]]:
    """Accuracy of ``posterior.predict`` on expert (s, a) pairs, best code -> mode matching.

    The confusion matrix (codes x modes) is matched one-to-one with
    :func:`scipy.optimize.linear_sum_assignment`; the number of codes may differ from the number
    of modes (unmatched predictions count as errors).

    Args:
        posterior: has ``predict(td)`` returning a code index per element (``[...]``).
        expert: expert data of any batch shape (``[episodes, T]`` or flat) with the posterior's
            inputs (``"observation"``, ``"action"``) and the true labels under ``mode_key``.
        mode_key: where the true mode labels are.
        num_codes: number of codes; default ``posterior.latent_dim``, else the largest predicted
            index + 1.

    Returns:
        ``(accuracy, code_to_mode)``: ``code_to_mode[k]`` is the mode matched to code ``k``, or
        -1 if code ``k`` is unmatched.

    Example:
        >>> import torch
        >>> from infogail_trl.experts import collect_circles_demos
        >>> demos = collect_circles_demos(episodes_per_mode=2, horizon=16)
        >>> class Oracle:  # predicts the true mode, relabelled 0->2, 1->0, 2->1
        ...     def predict(self, td):
        ...         return torch.tensor([2, 0, 1])[td["mode"]]
        >>> posterior_accuracy(Oracle(), demos)
        (1.0, [1, 2, 0])
    """
    if not callable(getattr(posterior, "predict", None)):
        raise TypeError(
            f"posterior_accuracy: posterior must have a predict(td) method, got {type(posterior)}"
        )
    if mode_key not in expert.keys(True):
        raise KeyError(
            f"posterior_accuracy: expert data has no {mode_key!r} entry (the true mode labels); "
            f"keys are {sorted(str(k) for k in expert.keys(True, True))}"
        )
    flat = expert.reshape(-1)
    if flat.numel() == 0:
        raise ValueError("posterior_accuracy: the expert data is empty")
    mode = flat.get(mode_key)
    if mode.shape != flat.batch_size:
        if mode.shape[len(flat.batch_size) :].numel() != 1:
            raise ValueError(
                f"posterior_accuracy: {mode_key!r} must hold one label per (s, a) pair, got shape "
                f"{tuple(expert.get(mode_key).shape)} for batch {tuple(expert.batch_size)}"
            )
        mode = mode.reshape(flat.batch_size)
    mode = _as_labels(f"posterior_accuracy: {mode_key!r}", mode)
    params = posterior.parameters() if isinstance(posterior, torch.nn.Module) else iter(())
    device = next(params, torch.empty(0)).device
    with torch.no_grad():
        preds = [
            posterior.predict(flat[i : i + _PREDICT_CHUNK].to(device)).reshape(-1)
            for i in range(0, flat.numel(), _PREDICT_CHUNK)
        ]
    pred = _as_labels("posterior_accuracy: posterior.predict", torch.cat(preds).cpu())
    if pred.shape != mode.shape:
        raise ValueError(
            f"posterior_accuracy: posterior.predict gave {pred.numel()} codes for "
            f"{mode.numel()} (s, a) pairs"
        )
    if num_codes is None:
        num_codes = getattr(posterior, "latent_dim", None) or int(pred.max()) + 1
    num_codes = int(num_codes)
    if int(pred.max()) >= num_codes:
        raise ValueError(
            f"posterior_accuracy: predicted code {int(pred.max())} is outside "
            f"[0, {num_codes - 1}] (num_codes={num_codes})"
        )
    num_modes = int(mode.max()) + 1
    counts = torch.zeros(num_codes, num_modes, dtype=torch.long)
    counts.index_put_((pred, mode.cpu()), torch.ones_like(pred), accumulate=True)
    counts_np = counts.numpy()
    code_to_mode = _match(counts_np)
    correct = sum(int(counts_np[k, m]) for k, m in enumerate(code_to_mode) if m >= 0)
    return correct / mode.numel(), code_to_mode


# --------------------------------------------------------------------------------------------
# Rollouts with fixed codes
# --------------------------------------------------------------------------------------------


def _iter_transforms(env: EnvBase) -> Iterator[Transform]:
    def walk(t: Transform) -> Iterator[Transform]:
        if isinstance(t, Compose):
            for sub in t.transforms:
                yield from walk(sub)
        else:
            yield t

    while isinstance(env, TransformedEnv):
        yield from walk(env.transform)
        env = env.base_env


def _find_latent(env: EnvBase, latent: LatentCode) -> LatentCode:
    found = [t for t in _iter_transforms(env) if isinstance(t, LatentCode)]
    if any(t is latent for t in found):
        return latent
    # A factory that builds a fresh LatentCode each call (a transform has a single parent):
    # use the env's own code transform writing the same key.
    same = [t for t in found if t.out_key == latent.out_key]
    if len(same) == 1:
        if same[0].dim != latent.dim or same[0].prior != latent.prior:
            raise ValueError(
                f"rollout_codes: the env's LatentCode (dim={same[0].dim}, prior={same[0].prior!r}) "
                f"differs from the given one (dim={latent.dim}, prior={latent.prior!r})"
            )
        return same[0]
    raise ValueError(
        "rollout_codes: env_factory(n) must return a TransformedEnv whose transforms include the "
        f"given LatentCode (or exactly one LatentCode writing {latent.out_key!r}); found "
        f"{len(same)} among {[type(t).__name__ for t in _iter_transforms(env)]}"
    )


def rollout_codes(
    policy: Callable[[TensorDictBase], TensorDictBase],
    env_factory: Callable[[int], EnvBase],
    latent: LatentCode,
    *,
    codes: torch.Tensor,
    episodes_per_code: int,
    steps: int,
    seed: int = 0,
    deterministic: bool = True,
) -> TensorDict:
    """Roll out ``policy`` with each code in ``codes`` held fixed, ``episodes_per_code`` times.

    One batched env of ``len(codes) * episodes_per_code`` envs is built with
    ``env_factory(batch_size)``; env ``i`` runs code ``codes[i // episodes_per_code]``. The env and
    torch are seeded with ``seed`` (torch's global RNG state is restored afterwards).

    Args:
        policy: reads ``"observation"`` and ``"latent"``, writes ``"action"``.
        env_factory: ``batch_size -> TransformedEnv`` whose transforms include ``latent``, or a
            fresh LatentCode with the same key, dim and prior (a transform has one parent, so a
            factory called more than once must build a fresh one; the env's own is then fixed).
        latent: the code transform to fix.
        codes: ``[num_codes, latent.dim]`` codes (one-hot, between one-hots, or continuous).
        episodes_per_code: rollouts per code.
        steps: steps per rollout (at most the env's horizon for one episode per rollout).
        seed: seed of the env and of torch during the rollout.
        deterministic: the policy's mean action (``ExplorationType.DETERMINISTIC``) or samples.

    Returns:
        The rollout, ``[num_codes * episodes_per_code, steps]``, with ``"code_index"`` (long): the
        row of ``codes`` each trajectory ran, repeated along time (``[:, 0]`` gives one per
        trajectory).

    Example:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from infogail_trl.envs import CirclesEnv
        >>> from infogail_trl.modules import make_policy
        >>> from infogail_trl.transforms import LatentCode
        >>> latent = LatentCode(3)
        >>> factory = lambda n: TransformedEnv(CirclesEnv(batch_size=n, horizon=8), latent)
        >>> pi = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
        >>> td = rollout_codes(
        ...     pi, factory, latent, codes=torch.eye(3), episodes_per_code=2, steps=8)
        >>> td.shape, td["code_index"][:, 0].tolist()
        (torch.Size([6, 8]), [0, 0, 1, 1, 2, 2])
    """
    codes = torch.as_tensor(codes, dtype=torch.float32)
    if codes.ndim != 2 or codes.shape[-1] != latent.dim or codes.shape[0] < 1:
        raise ValueError(
            f"rollout_codes: codes must have shape [num_codes, {latent.dim}], "
            f"got {tuple(codes.shape)}"
        )
    if episodes_per_code < 1:
        raise ValueError(f"rollout_codes: episodes_per_code must be >= 1, got {episodes_per_code}")
    if steps < 1:
        raise ValueError(f"rollout_codes: steps must be >= 1, got {steps}")
    n = codes.shape[0] * int(episodes_per_code)
    env = env_factory(n)
    if tuple(env.batch_size) != (n,):
        raise ValueError(
            f"rollout_codes: env_factory({n}) returned an env of batch size "
            f"{tuple(env.batch_size)}, expected ({n},)"
        )
    code_transform = _find_latent(env, latent)
    per_env = codes.repeat_interleave(int(episodes_per_code), 0)
    code_index = torch.arange(codes.shape[0]).repeat_interleave(int(episodes_per_code), 0)
    exploration = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with (
        torch.random.fork_rng(),
        torch.no_grad(),
        set_exploration_type(exploration),
        code_transform.fixed(per_env),
    ):
        torch.manual_seed(seed)
        env.set_seed(seed)
        td = env.rollout(steps, policy=policy, break_when_any_done=False)
    td.set("code_index", code_index.to(td.device)[:, None].expand(td.batch_size).clone())
    return td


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


# --------------------------------------------------------------------------------------------
# Circle fit and mode metrics
# --------------------------------------------------------------------------------------------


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
            is accepted, as :func:`rollout_codes` writes it).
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
    code_index = torch.as_tensor(code_index)
    if code_index.ndim == 2 and code_index.shape[0] == n:
        if not (code_index == code_index[:, :1]).all():
            raise ValueError("circle_mode_metrics: code_index [n_traj, T] must be constant in time")
        code_index = code_index[:, 0]
    if code_index.shape != (n,):
        raise ValueError(
            f"circle_mode_metrics: code_index must have shape [{n}], got {tuple(code_index.shape)}"
        )
    code_index = _as_labels("circle_mode_metrics: code_index", code_index.cpu())
    num_codes = int(num_codes)
    if num_codes < 1 or int(code_index.max()) >= num_codes:
        raise ValueError(
            f"circle_mode_metrics: code_index values must lie in [0, num_codes - 1] with "
            f"num_codes={num_codes}, got a maximum of {int(code_index.max())}"
        )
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

    num_modes = len(modes)
    counts = np.zeros((num_codes, num_modes), dtype=np.int64)
    for k, m in zip(code_index.tolist(), assigned.tolist(), strict=True):
        if m >= 0:
            counts[k, m] += 1
    totals = np.bincount(code_index.numpy(), minlength=num_codes)
    code_to_mode = _match(counts)
    code_share: list[float | None] = []
    for k, m in enumerate(code_to_mode):
        if m >= 0 and counts[k, m] == 0:
            code_to_mode[k] = -1
        if totals[k] == 0:
            code_share.append(None)
        else:
            code_share.append(float(counts[k, m] / totals[k]) if code_to_mode[k] >= 0 else 0.0)
    shares = [s for s in code_share if s is not None]
    reproduced = {code_to_mode[k] for k, s in enumerate(code_share) if s is not None and s > 0.5}
    return {
        "code_consistency": float(sum(shares) / len(shares)),
        "modes_reproduced": len(reproduced),
        "num_modes": num_modes,
        "circle_fit_error": float(fit_error),
        "code_to_mode": code_to_mode,
        "code_share": code_share,
        "code_counts": counts.tolist(),
        "none_share": float((assigned < 0).double().mean()),
        "trajectory_mode": assigned.tolist(),
        "mode_names": [m.name for m in modes],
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
    if codes is None:
        if not latent.discrete:
            raise ValueError(
                f"evaluate_circles: the {latent.prior!r} latent is continuous; pass codes "
                f"[num_codes, {latent.dim}] to evaluate"
            )
        codes = torch.eye(latent.dim)
    codes = torch.as_tensor(codes, dtype=torch.float32)
    td = rollout_codes(
        policy,
        env_factory,
        latent,
        codes=codes,
        episodes_per_code=episodes_per_code,
        steps=steps,
        seed=seed,
        deterministic=deterministic,
    )
    positions = trajectory_positions(td)
    code_index = td.get("code_index")[:, 0]
    metrics: dict[str, Any] = {"posterior_accuracy": None, "posterior_code_to_mode": None}
    if posterior is not None:
        acc, mapping = posterior_accuracy(
            posterior, expert, num_codes=latent.dim if latent.discrete else None
        )
        metrics["posterior_accuracy"] = acc
        metrics["posterior_code_to_mode"] = mapping
    metrics.update(
        circle_mode_metrics(
            positions, code_index, modes, num_codes=codes.shape[0], tolerance=tolerance
        )
    )
    metrics.update(
        num_codes=int(codes.shape[0]),
        episodes_per_code=int(episodes_per_code),
        steps=int(steps),
        seed=int(seed),
        deterministic=bool(deterministic),
    )
    if return_positions:
        metrics["positions"] = positions
        metrics["code_index"] = code_index
    return metrics


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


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


def _new_figure(ncols: int, size: float = 4.0) -> tuple[Any, list[Any]]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size * ncols, size), layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, list(axes)


def _save(fig: Any, path: Path | str) -> Path:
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
        >>> from infogail_trl.experts import collect_circles_demos
        >>> demos = collect_circles_demos(episodes_per_mode=1, horizon=64)
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "expert.png"
        >>> pos, mode = trajectory_positions(demos), demos["mode"][:, 0]
        >>> trajectory_figure(pos, mode, out, title="Expert").stat().st_size > 0
        True
    """
    fig, (ax,) = _new_figure(1)
    plot_trajectories(ax, positions, code_index, title=title, label=label)
    return _save(fig, path)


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
    fig, axes = _new_figure(len(panels))
    for ax, (title, pos, idx, *label) in zip(axes, panels, strict=True):
        plot_trajectories(ax, pos, idx, title=title, label=label[0] if label else "code")
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlim(float(mid[0]) - half, float(mid[0]) + half)
        ax.set_ylim(float(mid[1]) - half, float(mid[1]) + half)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def _jsonable(value: Any, where: str = "metrics") -> Any:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().tolist()
    elif isinstance(value, np.ndarray | np.generic):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _jsonable(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"write_report: {where} is not JSON-serialisable ({type(value).__name__})")


def _cell(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list | dict):
        return "`" + json.dumps(value, separators=(",", ":")) + "`"
    return str(value)


def write_report(
    run_dir: Path | str,
    *,
    metrics: dict[str, Any],
    config_yaml: str = "",
    figures: Sequence[Path | str] = (),
    title: str = "InfoGAIL run",
) -> Path:
    """Write ``report.md`` (metrics table, config, figures) and ``metrics.json`` into ``run_dir``.

    Both files are written atomically (temp file, then :func:`os.replace`). Tensors and numpy
    values in ``metrics`` become plain numbers or lists, non-finite floats become ``null``.
    ``metrics`` must hold :data:`REQUIRED_METRICS`. Returns the path of ``report.md``.

    Example:
        >>> import json, tempfile, pathlib
        >>> run = pathlib.Path(tempfile.mkdtemp())
        >>> m = {"posterior_accuracy": 0.97, "modes_reproduced": 3, "code_consistency": 1.0}
        >>> write_report(run, metrics=m, config_yaml="seed: 0\\n", title="demo").name
        'report.md'
        >>> json.loads((run / "metrics.json").read_text())["modes_reproduced"]
        3
    """
    run_dir = Path(run_dir)
    missing = [k for k in REQUIRED_METRICS if k not in metrics]
    if missing:
        raise KeyError(f"write_report: metrics lack the required keys {missing}")
    clean = _jsonable(dict(metrics))
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "metrics.json", json.dumps(clean, indent=2, allow_nan=False) + "\n")

    lines = [f"# {title}", "", "## Metrics", "", "| metric | value |", "|---|---|"]
    ordered = list(REQUIRED_METRICS) + [k for k in clean if k not in REQUIRED_METRICS]
    for key in ordered:
        if key in ("trajectory_mode",):
            continue
        lines.append(f"| {key} | {_cell(clean[key])} |")
    lines += ["", "Full metrics: [metrics.json](metrics.json)", ""]
    if figures:
        lines += ["## Figures", ""]
        for fig in figures:
            fig = Path(fig)
            try:
                link = fig.resolve().relative_to(run_dir.resolve()).as_posix()
            except ValueError:
                link = fig.resolve().as_posix()
            lines += [f"![{fig.stem}]({link})", ""]
    if config_yaml:
        lines += ["## Config", "", "```yaml", config_yaml.rstrip("\n"), "```", ""]
    report = run_dir / "report.md"
    atomic_write_text(report, "\n".join(lines))
    return report

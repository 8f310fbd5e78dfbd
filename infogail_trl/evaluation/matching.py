"""Codes against modes: posterior accuracy and per-code mode statistics, under the best matching.

Codes are not identifiable: InfoGAIL may learn code 2 for the expert's mode 0. Every score here
therefore first matches codes to modes one-to-one (Hungarian matching,
:func:`scipy.optimize.linear_sum_assignment`) and scores under the best matching, as the paper's
Table 1 does.

- :func:`posterior_accuracy`: Q(c|s,a)'s predicted code on expert (s, a) pairs against the true
  ``mode`` labels.
- :func:`code_mode_metrics`: given the mode each rollout followed (or none, -1), how
  consistently each code selects one mode and how many modes are reproduced; a task's mode
  metrics call it with its own per-trajectory mode assignment.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from tensordict import TensorDictBase

__all__ = [
    "CodePredictor",
    "as_labels",
    "check_code_index",
    "code_mode_metrics",
    "match_codes",
    "posterior_accuracy",
]

_PREDICT_CHUNK = 65536


@runtime_checkable
class CodePredictor(Protocol):
    """Anything with ``predict(td) -> code index [...]``, e.g. a
    :class:`~infogail_trl.modules.Posterior`."""

    def predict(self, tensordict: TensorDictBase) -> torch.Tensor: ...


def match_codes(counts: np.ndarray) -> list[int]:
    """One-to-one code -> mode matching maximising matched counts; -1 for unmatched codes.

    ``counts`` is the codes x modes count matrix.

    Example:
        >>> import numpy as np
        >>> match_codes(np.array([[0, 5], [4, 1], [0, 0]]))
        [1, 0, -1]
    """
    code_to_mode = [-1] * counts.shape[0]
    if counts.size == 0:
        return code_to_mode
    rows, cols = linear_sum_assignment(counts, maximize=True)
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        code_to_mode[r] = int(c)
    return code_to_mode


def as_labels(name: str, value: torch.Tensor) -> torch.Tensor:
    """``value`` as long labels >= 0 (integral floats accepted); errors start with ``name``."""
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
    mode = as_labels(f"posterior_accuracy: {mode_key!r}", mode)
    params = posterior.parameters() if isinstance(posterior, torch.nn.Module) else iter(())
    device = next(params, torch.empty(0)).device
    with torch.no_grad():
        preds = [
            posterior.predict(flat[i : i + _PREDICT_CHUNK].to(device)).reshape(-1)
            for i in range(0, flat.numel(), _PREDICT_CHUNK)
        ]
    pred = as_labels("posterior_accuracy: posterior.predict", torch.cat(preds).cpu())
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
    code_to_mode = match_codes(counts_np)
    correct = sum(int(counts_np[k, m]) for k, m in enumerate(code_to_mode) if m >= 0)
    return correct / mode.numel(), code_to_mode


def check_code_index(
    name: str, code_index: torch.Tensor, *, n: int, num_codes: int
) -> torch.Tensor:
    """The code of each of ``n`` trajectories as long ``[n]``, checked to lie in ``[0, num_codes)``.

    ``[n, T]`` constant in time is accepted (as :func:`~infogail_trl.evaluation.rollout_codes`
    writes it); errors start with ``name``.

    Example:
        >>> import torch
        >>> check_code_index("demo", torch.tensor([[0, 0], [2, 2]]), n=2, num_codes=3).tolist()
        [0, 2]
    """
    code_index = torch.as_tensor(code_index)
    if code_index.ndim == 2 and code_index.shape[0] == n:
        if not (code_index == code_index[:, :1]).all():
            raise ValueError(f"{name}: code_index [n_traj, T] must be constant in time")
        code_index = code_index[:, 0]
    if code_index.shape != (n,):
        raise ValueError(f"{name}: code_index must have shape [{n}], got {tuple(code_index.shape)}")
    code_index = as_labels(f"{name}: code_index", code_index.cpu())
    num_codes = int(num_codes)
    if num_codes < 1 or int(code_index.max()) >= num_codes:
        raise ValueError(
            f"{name}: code_index values must lie in [0, num_codes - 1] with "
            f"num_codes={num_codes}, got a maximum of {int(code_index.max())}"
        )
    return code_index


def code_mode_metrics(
    trajectory_mode: torch.Tensor,
    code_index: torch.Tensor,
    *,
    num_codes: int,
    num_modes: int,
) -> dict[str, Any]:
    """How consistently each code selects one mode, from the mode each trajectory followed.

    Codes are matched one-to-one to modes by :func:`match_codes` on the code x mode count
    matrix (trajectories that follow no mode, ``-1``, count for no mode).

    Args:
        trajectory_mode: ``[n_traj]`` the mode each trajectory followed, or -1 for none.
        code_index: ``[n_traj]`` the code each trajectory ran, in ``[0, num_codes)``.
        num_codes: number of codes.
        num_modes: number of expert modes (``trajectory_mode`` lies in ``[-1, num_modes)``).

    Returns:
        A JSON-serialisable dict: ``code_consistency`` (mean over codes with trajectories of the
        share of its trajectories that follow its matched mode), ``modes_reproduced`` (modes
        matched by a code with share > 0.5), ``num_modes``, ``code_to_mode`` (-1: unmatched),
        ``code_share``, ``code_counts`` (codes x modes), ``none_share``, ``trajectory_mode``.

    Example:
        >>> import torch
        >>> m = code_mode_metrics(torch.tensor([2, 2, 0, -1]), torch.tensor([0, 0, 1, 1]),
        ...                       num_codes=2, num_modes=3)
        >>> m["code_to_mode"], m["code_share"], m["modes_reproduced"], m["none_share"]
        ([2, 0], [1.0, 0.5], 1, 0.25)
    """
    assigned = torch.as_tensor(trajectory_mode).long().cpu()
    code_index = torch.as_tensor(code_index).long().cpu()
    if assigned.shape != code_index.shape or assigned.ndim != 1:
        raise ValueError(
            f"code_mode_metrics: trajectory_mode {tuple(assigned.shape)} and code_index "
            f"{tuple(code_index.shape)} must both have shape [n_traj]"
        )
    if assigned.numel() and (int(assigned.min()) < -1 or int(assigned.max()) >= num_modes):
        raise ValueError(
            f"code_mode_metrics: trajectory_mode values must lie in [-1, {num_modes - 1}]"
        )
    counts = np.zeros((num_codes, num_modes), dtype=np.int64)
    for k, m in zip(code_index.tolist(), assigned.tolist(), strict=True):
        if m >= 0:
            counts[k, m] += 1
    totals = np.bincount(code_index.numpy(), minlength=num_codes)
    code_to_mode = match_codes(counts)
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
        "num_modes": int(num_modes),
        "code_to_mode": code_to_mode,
        "code_share": code_share,
        "code_counts": counts.tolist(),
        "none_share": float((assigned < 0).double().mean()),
        "trajectory_mode": assigned.tolist(),
    }

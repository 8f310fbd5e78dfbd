"""Evaluate a trained policy per code: rollouts with fixed codes, posterior accuracy, mode metrics.

:func:`evaluate_codes` is task-blind: the task's ``mode_metrics(rollout, code_index, num_codes)``
says which mode each rollout followed (circles: a circle fit) and how well the codes select them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from infogail_trl.evaluation.matching import CodePredictor, posterior_accuracy
from infogail_trl.evaluation.rollouts import rollout_codes
from infogail_trl.transforms.latent_code import LatentCode

__all__ = [
    "CODE_SELECTION_METRICS",
    "POSTERIOR_METRICS",
    "ModeMetrics",
    "evaluate_codes",
    "selects_codes",
]

#: The scores of the posterior on the expert's pairs (no rollout needed).
POSTERIOR_METRICS = ("posterior_accuracy", "posterior_code_to_mode")

#: The scores of how codes select modes. With a single code there is no choice to score (its
#: posterior accuracy would be 1 and its "consistency" the share of rollouts that follow the one
#: mode, e.g. do not crash): :func:`evaluate_codes` sets them to None.
CODE_SELECTION_METRICS = (
    *POSTERIOR_METRICS,
    "modes_reproduced",
    "code_consistency",
)


def selects_codes(num_codes: int) -> bool:
    """Whether ``num_codes`` codes leave a choice to score (:data:`CODE_SELECTION_METRICS`).

    Example:
        >>> selects_codes(1), selects_codes(2)
        (False, True)
    """
    return int(num_codes) >= 2


#: ``mode_metrics(rollout [n_traj, T], code_index [n_traj], num_codes) -> dict``: a task's
#: per-code scores of the rollouts; must hold ``modes_reproduced`` and ``code_consistency``.
ModeMetrics = Callable[[TensorDictBase, torch.Tensor, int], dict[str, Any]]


def evaluate_codes(
    *,
    policy: Callable[[TensorDictBase], TensorDictBase],
    posterior: CodePredictor | None,
    env_factory: Callable[[int], EnvBase],
    latent: LatentCode,
    expert: TensorDictBase,
    mode_metrics: ModeMetrics,
    codes: torch.Tensor | None = None,
    episodes_per_code: int = 10,
    steps: int = 128,
    seed: int = 0,
    deterministic: bool = True,
    return_rollout: bool = False,
) -> dict[str, Any]:
    """Posterior accuracy on ``expert``, then ``mode_metrics`` of per-code rollouts, as one dict.

    Keys: ``posterior_accuracy`` (None without a posterior, e.g. BC), ``posterior_code_to_mode``,
    what ``mode_metrics`` returns, and the settings (``num_codes``, ``episodes_per_code``,
    ``steps``, ``seed``, ``deterministic``). With one code, :data:`CODE_SELECTION_METRICS` are
    None (nothing to select: traffic's runs without a latent code). Codes: the one-hot of each
    value for a discrete latent; for a continuous latent pass ``codes`` ``[num_codes, dim]``.
    ``return_rollout=True`` adds ``"rollout"``, the
    :func:`~infogail_trl.evaluation.rollout_codes` tensordict (not JSON-serialisable; pop it
    before writing the metrics).

    Example:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from infogail_trl.envs import CirclesEnv
        >>> from infogail_trl.experts import collect_circles_demos
        >>> from infogail_trl.modules import make_policy, make_posterior
        >>> from infogail_trl.transforms import LatentCode
        >>> latent = LatentCode(3)
        >>> factory = lambda n: TransformedEnv(CirclesEnv(batch_size=n, horizon=8), latent)
        >>> def ends_right(td, code_index, num_codes):  # a toy "mode": final x > 0
        ...     right = (td["next", "observation"][:, -1, -2] > 0).float()
        ...     return {"modes_reproduced": 1, "code_consistency": float(right.mean())}
        >>> m = evaluate_codes(
        ...     policy=make_policy(observation_dim=10, action_dim=2, latent_dim=3),
        ...     posterior=make_posterior(observation_dim=10, action_dim=2, latent_dim=3),
        ...     env_factory=factory, latent=latent,
        ...     expert=collect_circles_demos(episodes_per_mode=1, horizon=8),
        ...     mode_metrics=ends_right, episodes_per_code=2, steps=8)
        >>> sorted(m)[:4], m["num_codes"]
        (['code_consistency', 'deterministic', 'episodes_per_code', 'modes_reproduced'], 3)
    """
    if codes is None:
        if not latent.discrete:
            raise ValueError(
                f"evaluate_codes: the {latent.prior!r} latent is continuous; pass codes "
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
    code_index = td.get("code_index")[:, 0]
    single = not selects_codes(codes.shape[0])
    metrics: dict[str, Any] = dict.fromkeys(POSTERIOR_METRICS)
    if posterior is not None and not single:
        acc, mapping = posterior_accuracy(
            posterior, expert, num_codes=latent.dim if latent.discrete else None
        )
        metrics["posterior_accuracy"] = acc
        metrics["posterior_code_to_mode"] = mapping
    scores = mode_metrics(td, code_index, int(codes.shape[0]))
    missing = [k for k in ("modes_reproduced", "code_consistency") if k not in scores]
    if missing:
        raise KeyError(f"evaluate_codes: mode_metrics returned no {missing} (keys: {list(scores)})")
    metrics.update(scores)
    if single:
        metrics.update(dict.fromkeys(CODE_SELECTION_METRICS))
    metrics.update(
        num_codes=int(codes.shape[0]),
        episodes_per_code=int(episodes_per_code),
        steps=int(steps),
        seed=int(seed),
        deterministic=bool(deterministic),
    )
    if return_rollout:
        metrics["rollout"] = td
    return metrics

"""Does a policy respond to one of its inputs? Feedback diagnostics on expert states.

A driving policy that keeps its speed needs feedback: brake when too fast, accelerate when too
slow. Behaviour cloning learns that only where the demonstrations show it; with the scripted
drivers here the acceleration hardly depends on the speed (the target speed of each
demonstration is hidden), so a cloned policy holds no speed and drifts. These two numbers say
whether that is the case:

- :func:`input_response`: the mean change of the policy's *mean* action when one input of
  every state is shifted (e.g. the speed in ``aux`` by +5 m/s); no env, no rollout.
- :func:`action_input_correlation`: the correlation, in a dataset, between one action dimension
  and one input (the demonstrations' own feedback), optionally within groups (per episode).
- :func:`action_fit`: how well the mean action fits the demonstrations' (mean error, R^2 per
  action dimension), e.g. of a cloned policy on its training and held-out pairs, from
  :func:`code_averaged_action`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, set_interaction_type
from torchrl.envs.utils import ExplorationType

__all__ = [
    "action_fit",
    "action_input_correlation",
    "code_averaged_action",
    "input_response",
    "mean_action",
]


def _column(data: TensorDictBase, key: str, index: int) -> torch.Tensor:
    if key not in data.keys():
        raise KeyError(f"no key {key!r} in the data; it has {sorted(map(str, data.keys()))}")
    value = data.get(key)
    if value.ndim != data.batch_dims + 1 or not -value.shape[-1] <= index < value.shape[-1]:
        raise IndexError(
            f"{key!r} has shape {tuple(value.shape)} (batch {tuple(data.batch_size)}): "
            f"expected one feature dimension with an index {index} in it"
        )
    return value[..., index]


def mean_action(
    policy: TensorDictModuleBase, states: TensorDictBase, *, action_key: str = "action"
) -> torch.Tensor:
    """The policy's deterministic (mean) action on each of ``states`` (left unchanged).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> policy = TensorDictModule(lambda s: s.sum(-1, keepdim=True), ["obs"], ["action"])
        >>> mean_action(policy, TensorDict({"obs": torch.ones(2, 3)}, [2])).tolist()
        [[3.0], [3.0]]
    """
    with torch.no_grad(), set_interaction_type(ExplorationType.DETERMINISTIC):
        return policy(states.exclude(action_key).clone()).get(action_key)


def input_response(
    policy: TensorDictModuleBase,
    states: TensorDictBase,
    *,
    key: str,
    index: int,
    shifts: Sequence[float],
    action_key: str = "action",
) -> list[torch.Tensor]:
    """The mean action change when ``states[key][..., index]`` is shifted by each of ``shifts``.

    The policy runs on ``states`` with its deterministic (mean) action, once as they are and
    once per shift; returns, per shift, ``mean(action(shifted) - action(states))`` over the
    states, one value per action dimension. The states must hold every input of the policy
    (a code too, for a code-conditioned policy).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> policy = TensorDictModule(lambda s: -2.0 * s[..., :1], ["obs"], ["action"])
        >>> states = TensorDict({"obs": torch.randn(8, 3)}, [8])
        >>> [r.tolist() for r in input_response(policy, states, key="obs", index=0, shifts=[1.0])]
        [[-2.0]]
    """
    _column(states, key, index)  # names the key or index when they are wrong
    base = mean_action(policy, states, action_key=action_key)
    responses = []
    for shift in shifts:
        shifted = states.exclude(action_key).clone()
        shifted.get(key)[..., index] += float(shift)
        responses.append((mean_action(policy, shifted, action_key=action_key) - base).mean(0))
    return responses


def action_input_correlation(
    data: TensorDictBase,
    *,
    key: str,
    index: int,
    action_index: int = 0,
    action_key: str = "action",
    group_key: str | None = None,
) -> float:
    """Pearson correlation of ``data[action_key][..., action_index]`` with
    ``data[key][..., index]``; with ``group_key`` (e.g. ``"episode"``), of both after removing
    their group's means (the feedback within an episode).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> x = torch.arange(6.0)[:, None]
        >>> data = TensorDict({"obs": x, "action": -x}, [6])
        >>> action_input_correlation(data, key="obs", index=0)
        -1.0
    """
    inputs = _column(data, key, index).double().numpy().ravel()
    actions = _column(data, action_key, action_index).double().numpy().ravel()
    if group_key is not None:
        groups = data.get(group_key).reshape(-1).numpy()
        _, inverse, counts = np.unique(groups, return_inverse=True, return_counts=True)
        inputs, actions = (
            v - (np.bincount(inverse, weights=v) / counts)[inverse] for v in (inputs, actions)
        )
    if inputs.std() == 0 or actions.std() == 0:
        raise ValueError(
            f"action_input_correlation: {key!r}[{index}] or {action_key!r}[{action_index}] is "
            "constant (after removing group means): no correlation is defined"
        )
    return round(float(np.corrcoef(actions, inputs)[0, 1]), 6)


def code_averaged_action(
    policy: TensorDictModuleBase,
    states: TensorDictBase,
    *,
    code_key: str,
    codes: torch.Tensor,
    batch_size: int = 1000,
    action_key: str = "action",
) -> torch.Tensor:
    """The policy's mean action on each of ``states``, averaged over the rows of ``codes``
    (each set at ``code_key`` in turn; e.g. ``torch.eye(k)`` for a one-hot code), computed
    ``batch_size`` states at a time. ``states`` is left unchanged.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> policy = TensorDictModule(lambda o, c: o + c[..., :1], ["obs", "code"], ["action"])
        >>> states = TensorDict({"obs": torch.zeros(3, 1)}, [3])
        >>> code_averaged_action(policy, states, code_key="code", codes=torch.eye(2)).tolist()
        [[0.5], [0.5], [0.5]]
    """
    if codes.ndim != 2 or codes.shape[0] == 0:
        raise ValueError(
            f"codes: expected a [num_codes, code_dim] tensor, got {tuple(codes.shape)}"
        )
    parts = []
    for start in range(0, states.shape[0], batch_size):
        chunk = states[start : start + batch_size].exclude(action_key)  # a new (shallow) tensordict
        per_code = []
        for code in codes:
            chunk.set(code_key, code.expand(chunk.shape[0], -1))
            per_code.append(mean_action(policy, chunk, action_key=action_key))
        parts.append(torch.stack(per_code).mean(0))
    return torch.cat(parts)


def action_fit(predicted: torch.Tensor, target: torch.Tensor) -> dict[str, list[float]]:
    """Per action dimension: ``mean_error`` (mean of ``predicted - target``; a bias) and ``r2``
    (1 - mean squared error / the target's variance; NaN where the target is constant) over
    the leading dimension.

    Example:
        >>> import torch
        >>> target = torch.tensor([[0.0, 1.0], [1.0, 1.0], [2.0, 3.0]])
        >>> action_fit(target + torch.tensor([0.5, 0.0]), target)
        {'mean_error': [0.5, 0.0], 'r2': [0.625, 1.0]}
    """
    if predicted.shape != target.shape or target.ndim != 2:
        raise ValueError(
            f"action_fit: predicted {tuple(predicted.shape)} and target {tuple(target.shape)}: "
            "expected two [pairs, action_dim] tensors of the same shape"
        )
    error = (predicted - target).double()
    variance = target.double().var(0, unbiased=False)
    r2 = torch.where(variance > 0, 1.0 - error.pow(2).mean(0) / variance, float("nan"))
    return {
        "mean_error": [round(float(v), 6) for v in error.mean(0)],
        "r2": [round(float(v), 6) for v in r2],
    }

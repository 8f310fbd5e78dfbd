"""Policy rollouts with each code held fixed, the data of every per-code metric.

- :func:`rollout_codes`: one batched env, ``episodes_per_code`` envs per code, the code fixed on
  the env's :class:`~infogail_trl.transforms.LatentCode`; sampled or mean actions.
- :func:`find_latent`: the ``LatentCode`` among an env's transforms.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl.transforms.latent_code import LatentCode

__all__ = ["find_latent", "rollout_codes"]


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


def find_latent(env: EnvBase) -> LatentCode:
    """The one :class:`~infogail_trl.transforms.LatentCode` among ``env``'s transforms.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from infogail_trl.envs import CirclesEnv
        >>> from infogail_trl.transforms import LatentCode
        >>> latent = LatentCode(3)
        >>> find_latent(TransformedEnv(CirclesEnv(batch_size=2), latent)) is latent
        True
    """
    found = [t for t in _iter_transforms(env) if isinstance(t, LatentCode)]
    if len(found) != 1:
        raise ValueError(
            f"find_latent: expected exactly one LatentCode among the env's transforms, found "
            f"{len(found)} among {[type(t).__name__ for t in _iter_transforms(env)]}"
        )
    return found[0]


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

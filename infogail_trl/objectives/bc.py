"""Behaviour cloning with random codes: the authors' pretraining of pi(a | s, c)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.modules import ProbabilisticActor

from infogail_trl.transforms.latent_code import LatentCode

__all__ = ["bc_loss", "bc_pretrain"]


def bc_loss(policy: ProbabilisticActor, batch: TensorDictBase) -> torch.Tensor:
    """Mean squared error between the policy's mean action and the expert's action.

    With a fixed std this is the Gaussian negative log-likelihood up to constants.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.modules import make_policy
        >>> policy = make_policy(observation_dim=4, action_dim=2, latent_dim=3)
        >>> batch = TensorDict(observation=torch.zeros(8, 4), latent=torch.eye(3)[[0] * 8],
        ...                    action=torch.full((8, 2), 0.5), batch_size=[8])
        >>> loss = bc_loss(policy, batch)
        >>> loss.shape, bool(loss > 0), "loc" in batch.keys()  # the batch is left as it was
        (torch.Size([]), True, False)
    """
    expert_action = batch.get("action")
    td = batch.exclude("action", "loc", "scale", "action_log_prob").clone(False)
    dist = policy.get_dist(td)
    return (dist.deterministic_sample - expert_action).pow(2).sum(-1).mean()


def bc_pretrain(
    policy: ProbabilisticActor,
    expert: TensorDictBase,
    latent: LatentCode,
    *,
    epochs: int = 50,
    batch_size: int = 512,
    lr: float = 1e-3,
    seed: int = 0,
    device: torch.device | str | None = None,
) -> list[float]:
    """Fit the policy to expert (s, a) pairs, each given a random code from ``latent``'s prior.

    Returns the mean loss of each epoch. The expert's ``mode`` labels are never read. Minibatches
    are moved to ``device`` (default: where the policy's parameters are), so ``expert`` may be a
    memory-mapped TensorDict on the CPU.

    Example:
        >>> from infogail_trl.experts import collect_circles_demos
        >>> from infogail_trl.modules import make_policy
        >>> from infogail_trl.objectives import bc_pretrain
        >>> from infogail_trl.transforms import LatentCode
        >>> demos = collect_circles_demos(episodes_per_mode=2, horizon=32).reshape(-1)
        >>> pi = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
        >>> losses = bc_pretrain(pi, demos, LatentCode(3), epochs=5)
        >>> losses[-1] < losses[0]
        True
    """
    if expert.ndim != 1:
        expert = expert.reshape(-1)
    data = expert.select(*[k for k in policy.in_keys if k != latent.out_key], "action")
    optim = torch.optim.Adam(policy.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    device = next(policy.parameters()).device if device is None else torch.device(device)
    losses = []
    for _ in range(epochs):
        perm = torch.randperm(data.shape[0], generator=gen)
        total, count = 0.0, 0
        for idx in perm.split(batch_size):
            batch = data[idx].clone().to(device)
            latent(batch)
            loss = bc_loss(policy, batch)
            optim.zero_grad()
            loss.backward()
            optim.step()
            total += loss.item() * len(idx)
            count += len(idx)
        losses.append(total / count)
    return losses

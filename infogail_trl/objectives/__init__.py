"""Objectives: the InfoGAIL critic and posterior losses, TRPO, PPO (torchrl) and BC pretraining."""

from infogail_trl.objectives.bc import bc_loss, bc_pretrain
from infogail_trl.objectives.critic_loss import CRITIC_LOSSES, CriticLoss, check_reward_pair
from infogail_trl.objectives.infogail_loss import InfoGAILLoss
from infogail_trl.objectives.posterior_loss import PosteriorLoss
from infogail_trl.objectives.trpo import TRPOLoss, trpo_step

__all__ = [
    "CRITIC_LOSSES",
    "CriticLoss",
    "InfoGAILLoss",
    "PosteriorLoss",
    "TRPOLoss",
    "bc_loss",
    "bc_pretrain",
    "check_reward_pair",
    "trpo_step",
]

"""Objectives: the InfoGAIL critic/posterior loss, TRPO, PPO (torchrl) and BC pretraining."""

from infogail_trl.objectives.bc import bc_loss, bc_pretrain
from infogail_trl.objectives.infogail_loss import CRITIC_LOSSES, InfoGAILLoss
from infogail_trl.objectives.trpo import TRPOLoss, trpo_step

__all__ = ["CRITIC_LOSSES", "InfoGAILLoss", "TRPOLoss", "bc_loss", "bc_pretrain", "trpo_step"]

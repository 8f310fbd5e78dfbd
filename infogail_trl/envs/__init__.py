"""Environments: the paper's synthetic circles task (driving scenarios come later)."""

from infogail_trl.envs.circles import HISTORY, CirclesEnv
from infogail_trl.envs.gym_circles import CirclesGymEnv, register_envs

register_envs()

__all__ = ["HISTORY", "CirclesEnv", "CirclesGymEnv", "register_envs"]

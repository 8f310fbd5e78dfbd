"""Environments: the synthetic circles task and the driving scenarios (pass, turn, traffic).

The driving envs live in :mod:`infogail_trl.envs.driving` (imports highway-env); their
gymnasium ids are registered here without importing it.
"""

from infogail_trl.envs.circles import HISTORY, CirclesEnv
from infogail_trl.envs.gym_circles import DRIVING_GYM_IDS, CirclesGymEnv, register_envs

register_envs()

__all__ = ["DRIVING_GYM_IDS", "HISTORY", "CirclesEnv", "CirclesGymEnv", "register_envs"]

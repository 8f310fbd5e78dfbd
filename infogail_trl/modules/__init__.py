"""Builders of the four networks: policy pi(a|s,c), critic D(s,a), posterior Q(c|s,a), V(s,c)."""

from infogail_trl.modules.critic import make_critic
from infogail_trl.modules.networks import StateBody
from infogail_trl.modules.policy import GaussianPolicyNet, make_policy
from infogail_trl.modules.posterior import Posterior, make_posterior
from infogail_trl.modules.value import make_value

__all__ = [
    "GaussianPolicyNet",
    "Posterior",
    "StateBody",
    "make_critic",
    "make_policy",
    "make_posterior",
    "make_value",
]

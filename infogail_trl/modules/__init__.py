"""Builders of the four networks: policy pi(a|s,c), critic D(s,a), posterior Q(c|s,a), V(s,c)."""

from infogail_trl.modules.critic import fit_critic_inputs, make_critic
from infogail_trl.modules.networks import (
    LAYOUTS,
    AdditiveCodeBody,
    AuxSubset,
    Body,
    InputSubset,
    StandardizedVectors,
    StateBody,
    conv_trunk,
)
from infogail_trl.modules.policy import GaussianPolicyNet, init_head_, make_policy
from infogail_trl.modules.posterior import Posterior, make_posterior
from infogail_trl.modules.value import make_value

__all__ = [
    "LAYOUTS",
    "AdditiveCodeBody",
    "AuxSubset",
    "InputSubset",
    "Body",
    "GaussianPolicyNet",
    "Posterior",
    "StandardizedVectors",
    "StateBody",
    "conv_trunk",
    "fit_critic_inputs",
    "init_head_",
    "make_critic",
    "make_policy",
    "make_posterior",
    "make_value",
]

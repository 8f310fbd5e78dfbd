"""TorchRL transforms of InfoGAIL: latent code, ResNet features, and reward terms that compose."""

from infogail_trl.transforms._learned_reward import TERM_ORDER, TERMS_KEY, RewardTermTransform
from infogail_trl.transforms.critic_reward import CONVENTIONS, CriticReward, critic_reward
from infogail_trl.transforms.latent_code import PRIORS, LatentCode
from infogail_trl.transforms.posterior_reward import PosteriorReward
from infogail_trl.transforms.resnet_features import ResNetFeatures, ResNetWeightsError
from infogail_trl.transforms.reward_augmentation import RewardAugmentation

__all__ = [
    "CONVENTIONS",
    "PRIORS",
    "TERMS_KEY",
    "TERM_ORDER",
    "CriticReward",
    "LatentCode",
    "PosteriorReward",
    "ResNetFeatures",
    "ResNetWeightsError",
    "RewardAugmentation",
    "RewardTermTransform",
    "critic_reward",
]

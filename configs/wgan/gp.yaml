# @package _global_
# A Wasserstein critic made Lipschitz by a gradient penalty instead (WGAN-GP, Gulrajani et al.
# 2017: 10 x (||grad D|| - 1)^2 on interpolates; Adam 1e-3, betas (0.5, 0.9)): the setting that
# works on circles (README, "Why the paper's WGAN critic with weight clipping fails on circles").
# `wgan=gp` on the command line swaps it into a preset's WGAN rows; its GAN rows keep theirs.
trainer:
  # a Wasserstein score is no logit: its reward is -D (check_reward_pair)
  critic_reward: wgan
  critic_loss: wgan_gp
  critic_lr: 1.0e-3

# @package _global_
# Table 2, row "InfoGAIL\WGAN": the traffic preset with the GAN objective instead of the WGAN
# critic (BCE + Adam 1e-3 and the reward log(1-D) - log D: algo=infogail's GAN defaults), the
# reward scale, survival constant, reward augmentation and replay buffer unchanged.
defaults:
  - traffic

name: traffic_no_wgan
trainer:
  critic_loss: gan
  critic_lr: 1.0e-3
  critic_reward: gan_logit

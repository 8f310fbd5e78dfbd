# @package _global_
# Table 2, row "GAIL": none of the techniques (GAN objective, no reward augmentation, no replay
# buffer); BC initialisation, TRPO, networks, reward scale and survival constant as the traffic
# preset.
defaults:
  - traffic
  - override /algo: gail
  - override /reward_augmentation: none

name: traffic_gail
trainer:
  critic_loss: gan
  critic_lr: 1.0e-3
  critic_reward: gan_logit
  replay_buffer: false

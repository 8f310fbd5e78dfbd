# @package _global_
# Table 2, row "InfoGAIL\RA": the traffic preset without reward augmentation (lambda0 = 0); the
# survival constant stays (it is the termination handling of every adversarial row).
defaults:
  - traffic
  - override /reward_augmentation: none

name: traffic_no_ra

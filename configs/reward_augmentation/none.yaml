# @package _global_
# No reward augmentation: the policy's reward is the imitation reward alone (lambda0 = 0).
trainer:
  lambda_env: 0.0

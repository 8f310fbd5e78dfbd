# @package _global_
# Profile `quick` on traffic, after configs/profile/quick.yaml: 20-step episodes (tests).
env:
  horizon: 20
trainer:
  replay_buffer_size: 200
  # no latent code (a 1-value code): nothing for Q to infer
  posterior_steps: 0

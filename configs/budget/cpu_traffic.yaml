# @package _global_
# Profile `cpu` on traffic (Table 2), after configs/profile/cpu.yaml: 500-step episodes cost 5x
# a pass episode, so 4 trajectories per iteration (the authors' 10) and 40 iterations, for a
# table of 3 seeds x 6 trained rows in a few hours on a 2-core machine (README, Table 2).
env:
  n_envs: 4
trainer:
  iterations: 40
  # no latent code (a 1-value code): nothing for Q to infer
  posterior_steps: 0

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
  # the experiment's BC (the authors' 50 epochs of 500 pairs), not the profile's cut to 10 of
  # 256: on traffic the cut BC is under-fitted, and every row starts from it (README, Table 2:
  # measured on BC alone, then every row; the preset since 2026-12-25); about 70 s more a run
  bc_epochs: 50
  bc_batch_size: 500

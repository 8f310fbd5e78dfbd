# @package _global_
# Table 2 (paper, section 4.5), row "InfoGAIL (ours)": long-horizon driving among IDM/MOBIL cars
# with every technique: a WGAN critic with weight clipping (wgan=clip: RMSprop 5e-5, +-0.01;
# wgan=gp swaps in a gradient penalty for this row, \RA and \RB: README, traffic), reward
# augmentation (reward_augmentation=lane_speed: lambda0 = 1 times the speed along the lane /
# 30 m/s, "drive faster"), a generated-sample replay buffer; TRPO, BC initialisation, the pass preset's
# reward r = 2 + 0.1 * (-D) (+ lambda0 * speed), the 2 per step alive being the termination
# handling every adversarial row has (without it the imitation reward makes crashing pay).
# No latent code in these runs (the paper's "we do not use any latent code"): a 1-value code,
# no posterior steps, lambda_info = 0. The ablations (traffic_no_wgan, traffic_no_ra,
# traffic_no_rb, traffic_gail, traffic_bc) are this preset with one change each.
defaults:
  - override /env: traffic
  - override /algo: infogail
  - override /model: visual
  - override /policy_opt: trpo
  - override /reward_augmentation: lane_speed
  - override /wgan: clip

name: traffic_infogail
latent:
  dim: 1
env:
  # the authors' 10 trajectories per iteration
  n_envs: 10
trainer:
  iterations: 150
  replay_buffer: true
  # the authors' 75 paths, of 500 steps here
  replay_buffer_size: 37500
  critic_reward: wgan
  critic_reward_scale: 0.1
  critic_reward_offset: 2.0
  termination: survival_offset
  # 120 - 20 i critic steps for i <= 5, then 20
  critic_steps: 20
  critic_warmup_steps: 100
  critic_warmup_iterations: 5
  critic_batch_size: 500
  # no latent code: nothing for Q to infer
  lambda_info: 0.0
  posterior_steps: 0
  value_lr: 1.0e-4
  value_minibatch: 500
  bc_epochs: 50
  bc_lr: 1.0e-3
  bc_batch_size: 500
  eval_every: 10
  checkpoint_every: 10
eval:
  # on held-out scenarios: evaluation envs are seeded with seed + seed_offset, training envs
  # with seed, seed + 1, ... (one per env)
  episodes_per_code: 20
  seed_offset: 1000000
  # the same scenarios again with each policy's mean action: Table 2 with both
  mean_action_rollouts: true

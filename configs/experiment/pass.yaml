# @package _global_
# Visual InfoGAIL on pass (paper, section 4.4, Table 1, Figure 4) with the authors' recipe:
# BC initialisation, WGAN critic with weight clipping (RMSprop 5e-5, +-0.01), a generated-sample
# replay buffer, TRPO, the reward r = 2 + 0.1 * (-D) + log Q (their "stay alive" constant; our D
# is high on generated pairs, hence -D), posterior Adam 1e-4 x 50 steps. The policy and V read
# the frozen trunk's `features` (env.features: the CPU profile), D and Q the 50x50 frame.
# Departures from the authors' (measured, see README) are stated where made.
defaults:
  - override /env: pass
  - override /algo: infogail
  - override /model: visual
  - override /policy_opt: trpo
  - override /wgan: clip

name: pass_infogail
latent:
  dim: 2
env:
  # the authors' 10 trajectories per iteration
  n_envs: 10
  demos:
    # 30 % of each mode's demonstrations are held out: the posterior is scored on them
    heldout_share: 0.3
    split_seed: 0
trainer:
  iterations: 150
  replay_buffer: true
  # the authors' 75 paths of 100 steps
  replay_buffer_size: 7500
  critic_reward: wgan
  critic_reward_scale: 0.1
  critic_reward_offset: 2.0
  termination: survival_offset
  # 120 - 20 i critic steps for i <= 5, then 20
  critic_steps: 20
  critic_warmup_steps: 100
  critic_warmup_iterations: 5
  critic_batch_size: 500
  posterior_lr: 1.0e-4
  posterior_steps: 50
  posterior_batch_size: 500
  lambda_info: 1.0
  value_lr: 1.0e-4
  value_minibatch: 500
  bc_epochs: 50
  bc_lr: 1.0e-3
  bc_batch_size: 500
  eval_every: 10
  checkpoint_every: 10
eval:
  episodes_per_code: 20

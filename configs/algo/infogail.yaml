# @package _global_
# InfoGAIL: WGAN critic (RMSprop, weight clipping) + posterior Q with lambda_info > 0, from BC.
algo:
  name: infogail
trainer:
  iterations: 80
  replay_buffer: true
  replay_buffer_size: 16384
  critic_loss: wgan
  critic_lr: 5.0e-4
  critic_clip: 0.01
  critic_steps: 10
  critic_batch_size: 512
  posterior_lr: 1.0e-4
  posterior_steps: 50
  posterior_batch_size: 512
  lambda_info: 0.5
  lambda_env: 0.0
  normalize_critic_reward: true
  bc_epochs: 20
  bc_lr: 1.0e-3
  eval_every: 10
  checkpoint_every: 10

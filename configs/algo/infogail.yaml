# @package _global_
# InfoGAIL: critic D + posterior Q with lambda_info > 0, policy from BC (paper, Algorithm 2).
# On circles the GAN critic (BCE, Adam) is the default: measured faster and more reliable here
# than WGAN + weight clipping, which is `trainer.critic_loss=wgan trainer.critic_lr=5e-5`
# (the paper's TORCS setting; see README).
algo:
  name: infogail
  adversarial: true
trainer:
  iterations: 120
  # generated-sample replay buffer ("RB"); false = InfoGAIL\RB (current batch only)
  replay_buffer: true
  replay_buffer_size: 16384
  # critic D: gan | wgan (RMSprop + clipping) | wgan_gp
  critic_loss: gan
  critic_lr: 1.0e-3
  critic_clip: 0.01
  critic_gp_coef: 10.0
  critic_steps: 10
  critic_warmup_steps: 0
  critic_warmup_iterations: 0
  critic_batch_size: 512
  # posterior Q(c|s,a)
  posterior_lr: 5.0e-4
  posterior_steps: 50
  posterior_batch_size: 512
  # reward = scale * r(D) + offset + lambda_info * log Q + lambda_env * env_reward
  # (lambda_env: the reward_augmentation group)
  lambda_info: 0.3
  # gan_logit = log(1-D) - log D: does not saturate where D is sure (measured: 3/3 modes on
  # seeds where -log D collapsed two codes onto one mode)
  critic_reward: gan_logit   # auto | wgan (-D) | gan (-log D) | gan_logit
  critic_reward_scale: 1.0
  critic_reward_offset: 0.0
  # episodes that end early (driving: crash, off-road): forbid | survival_offset (needs
  # critic_reward_offset > 0: the authors' constant per step alive)
  termination: forbid
  normalize_critic_reward: false
  entropy_coef: 0.0
  # behaviour cloning with random codes (the policy's initialisation)
  bc_epochs: 20
  bc_lr: 1.0e-3
  bc_batch_size: 512
  eval_every: 10
  checkpoint_every: 10
  progress_bar: true

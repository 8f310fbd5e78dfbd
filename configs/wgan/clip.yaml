# @package _global_
# The Wasserstein critic of the paper and the authors' code: Lipschitz by weight clipping
# (RMSprop 5e-5, weights clipped to +-0.01 after each step). Picked by the presets' WGAN rows
# (pass, turn, traffic: `override /wgan: clip`); rows with a GAN critic set their own
# trainer.critic_* after this, so `wgan=gp` on the command line changes the WGAN rows alone.
trainer:
  # a Wasserstein score is no logit: its reward is -D (check_reward_pair)
  critic_reward: wgan
  critic_loss: wgan
  critic_lr: 5.0e-5
  critic_clip: 0.01

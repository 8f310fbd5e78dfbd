# @package _global_
# A tiny budget that exercises every step of a visual experiment in seconds (tests, smoke runs):
# small frames, 2 envs, short episodes; its numbers mean nothing.
profile_name: quick
env:
  n_envs: 2
  demos:
    episodes_per_mode: 3
  frame:
    width: 64
    height: 32
  features:
    arch: resnet18
    layer: layer1
    resize: null
model:
  conv_channels: [8, 8]
  hidden: [32, 32]
  critic_hidden: [32, 32]
  posterior_hidden: [32, 32]
  critic_conv_channels: [8, 8, 8]
  posterior_conv_channels: [8, 8, 8]
trainer:
  iterations: 2
  critic_steps: 2
  critic_warmup_steps: 0
  critic_batch_size: 64
  posterior_steps: 2
  posterior_batch_size: 64
  value_epochs: 1
  bc_epochs: 1
  bc_batch_size: 64
  eval_every: 1
  checkpoint_every: 1
  progress_bar: false
eval:
  episodes_per_code: 2

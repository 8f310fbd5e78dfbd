# @package _global_
# The compute budget of a visual driving experiment on a 2-core CPU (chosen by measurement; see
# README "Visual InfoGAIL"): the trunk is the env's CPU trunk (resnet18 cut at layer2 on the
# half-size 55x100 frame: 128x7x13, the authors' 7x13 grid), the policy's convs are 32 wide
# instead of 256, D takes fewer, smaller steps per iteration than the authors' 10-20 of 500 and Q
# the authors' 50 steps but of 256 (10 until 2026-12-21: README, "50 posterior steps"), and
# TRPO's Fisher-vector products use every 5th sample (as OpenAI baselines' TRPO; one TRPO step
# 3.8-4.1 s -> 0.86 s on a 1000-frame batch, README). Everything else is the
# experiment's (the authors' recipe).
profile_name: cpu
threads: 2
model:
  conv_channels: [32, 32]
trainer:
  iterations: 60
  critic_steps: 5
  critic_warmup_steps: 25
  critic_batch_size: 256
  posterior_steps: 50
  posterior_batch_size: 256
  value_minibatch: 256
  fisher_stride: 5
  bc_epochs: 10
  bc_batch_size: 256
eval:
  episodes_per_code: 20

# @package _global_
# Behaviour cloning with random codes: the pretraining step alone.
defaults:
  - infogail
algo:
  name: bc
trainer:
  iterations: 0
  bc_epochs: 50

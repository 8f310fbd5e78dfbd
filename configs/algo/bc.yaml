# @package _global_
# Behaviour cloning with random codes: the pretraining step alone.
defaults:
  - infogail
algo:
  name: bc
  adversarial: false   # no critic / posterior / policy-gradient iterations
trainer:
  bc_epochs: 50

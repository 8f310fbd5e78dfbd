# @package _global_
# GAIL baseline (the paper's footnote): pi(a|s,c) gets the code, but lambda_info = 0.
defaults:
  - infogail
algo:
  name: gail
trainer:
  lambda_info: 0.0

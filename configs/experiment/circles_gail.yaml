# @package _global_
# GAIL baseline on circles: the same pipeline with lambda_info = 0.
defaults:
  - override /env: circles
  - override /algo: gail

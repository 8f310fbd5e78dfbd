# @package _global_
# Behaviour cloning baseline on circles.
defaults:
  - override /env: circles
  - override /algo: bc

# @package _global_
# InfoGAIL on the three-circles task (paper, section 4.1, Figure 2).
defaults:
  - override /env: circles
  - override /algo: infogail

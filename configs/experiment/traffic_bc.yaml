# @package _global_
# Table 2, row "Behavior Cloning": the traffic preset's BC initialisation alone.
defaults:
  - traffic
  - override /algo: bc

name: traffic_bc

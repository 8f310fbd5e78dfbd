# @package _global_
# Table 2, row "InfoGAIL\RB": the traffic preset without the replay buffer: D is trained on the
# latest rollouts only.
defaults:
  - traffic

name: traffic_no_rb
trainer:
  replay_buffer: false

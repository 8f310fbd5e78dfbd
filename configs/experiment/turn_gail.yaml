# @package _global_
# GAIL baseline on turn: the turn preset with lambda_info = 0 (pi still reads the code; Q is
# trained as a probe and scored, but does not enter the reward). lambda_info is set here too:
# the turn preset's own trainer.lambda_info (merged after the algo group) would win otherwise.
defaults:
  - turn
  - override /algo: gail

name: turn_gail
trainer:
  lambda_info: 0.0

# @package _global_
# Profile `cpu` on turn, after configs/profile/cpu.yaml: 120 iterations, not the profile's 60
# (the authors' 150 cut less). With the speed-blind Q (configs/experiment/turn.yaml) the codes
# part by lane after 60 iterations and keep it to 120 (README, turn: held-out Q 0.868, modes 3 of
# 6, consistency 0.508 at 120 on 3 seeds); every turn row (InfoGAIL, GAIL, BC) trains with it.
trainer:
  iterations: 120

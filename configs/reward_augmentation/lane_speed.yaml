# @package _global_
# Reward augmentation (paper, section 3.2) "drive faster" (section 4.5): lambda0 times the env's
# own reward, which on traffic is the speed along the lane / 30 m/s, paid every step alive
# (infogail_trl/envs/driving.py, TrafficEnv). lambda0 = 1: about 0.75 per step at the
# demonstrations' 22.8 m/s, next to the survival constant 2 and 0.1 x r(D) of the traffic preset.
trainer:
  lambda_env: 1.0

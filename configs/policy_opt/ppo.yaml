# @package trainer
# PPO through torchrl's ClipPPOLoss (value loss included; one Adam over policy and value).
# Measured on circles (bench/circles.py, seeds 0-2, target: posterior accuracy >= 0.95 and 3/3
# modes within 150 iterations): 10 epochs of minibatches of 512 reached it on 1 of 3 seeds (seed 0
# at 70 iterations); 4 epochs of 1024 on none; clip 0.1, gamma 0.9, lr 1e-4 or 10 x 1024 no
# better (1 of 3 or 1 of 2); lr 1e-3 diverged. The misses are two codes sharing one mode. TRPO
# (trpo.yaml) reaches the target on 3 of 3.
policy_optimizer: ppo
gamma: 0.95
gae_lambda: 0.97
ppo_clip: 0.2
ppo_epochs: 10
ppo_minibatch: 512
ppo_lr: 3.0e-4

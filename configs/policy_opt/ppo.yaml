# @package trainer
# PPO through torchrl's ClipPPOLoss (value loss included).
policy_optimizer: ppo
gamma: 0.95
gae_lambda: 0.97
ppo_clip: 0.2
ppo_epochs: 4
ppo_minibatch: 1024
ppo_lr: 3.0e-4

# @package trainer
# TRPO as in the authors' code: max KL 0.01, CG damping 0.1, 10 CG iterations, 10 backtracks.
policy_optimizer: trpo
gamma: 0.95
gae_lambda: 0.97
max_kl: 0.01
cg_damping: 0.1
cg_iters: 10
line_search_steps: 10
line_search_ratio: 0.8
value_lr: 1.0e-3
value_epochs: 5
value_minibatch: 512
# Fisher-vector products on every k-th sample of the batch (1: all of it, the authors'; OpenAI
# baselines' TRPO uses 5)
fisher_stride: 1

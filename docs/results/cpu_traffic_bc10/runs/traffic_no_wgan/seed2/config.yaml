env:
  task: infogail_trl.tasks.driving:TrafficTask
  name: traffic
  n_envs: 4
  horizon: 500
  frame:
    width: 200
    height: 110
  small_size: 50
  features:
    arch: resnet18
    layer: layer2
    weights: null
    seed: 0
    resize:
    - 55
    - 100
    batch_size: 256
  scenario: {}
  expert: {}
  demos:
    path: data/demos/traffic_e20_h500_s0.mcap
    episodes_per_mode: 20
    seed: 0
algo:
  name: infogail
  adversarial: true
trainer:
  iterations: 40
  replay_buffer: true
  replay_buffer_size: 37500
  critic_loss: gan
  critic_lr: 0.001
  critic_clip: 0.01
  critic_gp_coef: 10.0
  critic_steps: 5
  critic_warmup_steps: 25
  critic_warmup_iterations: 5
  critic_batch_size: 256
  posterior_lr: 0.0005
  posterior_steps: 0
  posterior_batch_size: 256
  lambda_info: 0.0
  critic_reward: gan_logit
  critic_reward_scale: 0.1
  critic_reward_offset: 2.0
  termination: survival_offset
  normalize_critic_reward: false
  entropy_coef: 0.0
  bc_epochs: 10
  bc_lr: 0.001
  bc_batch_size: 256
  eval_every: 10
  checkpoint_every: 10
  progress_bar: false
  lambda_env: 1.0
  policy_optimizer: trpo
  gamma: 0.95
  gae_lambda: 0.97
  max_kl: 0.01
  cg_damping: 0.1
  cg_iters: 10
  line_search_steps: 10
  line_search_ratio: 0.8
  value_lr: 0.0001
  value_epochs: 5
  value_minibatch: 256
  fisher_stride: 5
collector:
  kind: single
  num_workers: 1
model:
  hidden:
  - 256
  - 128
  critic_hidden:
  - 256
  - 128
  posterior_hidden:
  - 256
  - 128
  activation: leaky_relu_0.3
  critic_activation: leaky_relu_0.3
  posterior_activation: leaky_relu_0.3
  layout: additive
  value_layout: concat
  conv_channels:
  - 32
  - 32
  conv_strides:
  - 1
  - 2
  critic_conv_channels:
  - 32
  - 64
  - 128
  critic_conv_strides:
  - 2
  - 2
  - 2
  posterior_conv_channels:
  - 32
  - 64
  - 128
  posterior_conv_strides:
  - 2
  - 2
  - 2
  log_std:
  - -2.8
  - -2.5
  learn_std: false
  bounded: true
  head_init_std: 0.0001
name: traffic_no_wgan
seed: 2
device: auto
resume: null
resume_allow_config_change: false
threads: 1
data_root: /work/main
latent:
  dim: 1
  prior: categorical
  probs: null
eval:
  episodes_per_code: 20
  deterministic: false
  rollouts_during_training: false
  seed_offset: 1000000
logger:
  backend: csv
profile_name: cpu

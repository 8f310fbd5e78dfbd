# infogail-trl: top-level hydra config. `infogail-train experiment=circles` picks a preset;
# any field can be overridden on the command line (e.g. trainer.iterations=50 seed=3).
defaults:
  - env: circles
  - algo: infogail
  - policy_opt: trpo
  - collector: single
  - _self_
  - experiment: null

name: ${env.name}_${algo.name}
seed: 0
# auto: cuda if available, else cpu; or cpu, cuda, cuda:N (networks, buffers, losses)
device: auto
# a checkpoint to continue from (its run folder is reused and its logs appended to); the run's
# config must match the checkpoint's folder's config.yaml, except trainer.iterations and
# bookkeeping fields; true (or a list of fields, e.g. [trainer.lambda_info]) accepts differences
resume: null
resume_allow_config_change: false
# intra-op threads of torch; 1 is fastest for the small circles networks on a 2-core machine
threads: 1
# root for relative data paths (demos); defaults to the directory the command was run from
data_root: ${hydra:runtime.cwd}

latent:
  dim: 3
  prior: categorical   # categorical | uniform | gaussian
  probs: null

model:
  hidden: [128, 128]
  critic_hidden: [128, 128]
  posterior_hidden: [128, 128]
  activation: tanh
  # piecewise-linear: a weight-clipped WGAN critic with tanh units collapses to a linear map
  critic_activation: leaky_relu
  posterior_activation: tanh
  log_std: -2.0
  learn_std: false
  bounded: false

eval:
  episodes_per_code: 30
  # sampled rollouts: a code that does not select a mode shows as a mixture (code consistency)
  deterministic: false
  rollouts_during_training: false

logger:
  backend: csv   # csv | tensorboard | none

hydra:
  run:
    # a resumed run continues in its checkpoint's folder
    dir: ${infogail.run_dir:${resume},'outputs/${name}/seed${seed}_${now:%Y%m%d-%H%M%S}'}
  sweep:
    dir: multirun/${now:%Y%m%d-%H%M%S}
    subdir: ${name}_seed${seed}
  job:
    chdir: false

# infogail-trl: top-level hydra config. `infogail-train experiment=circles` picks a preset;
# any field can be overridden on the command line (e.g. trainer.iterations=50 seed=3).
defaults:
  - env: circles
  - algo: infogail
  # the Wasserstein critic's Lipschitz constraint of the presets' WGAN rows (pass, turn, traffic:
  # clip, the paper's): clip | gp; rows whose own file sets a GAN critic (traffic_no_wgan,
  # traffic_gail) keep it
  - wgan: null
  # lambda0 x the env's own reward (paper, section 3.2): none | lane_speed (traffic)
  - reward_augmentation: none
  - policy_opt: trpo
  - collector: single
  - model: mlp
  - _self_
  - experiment: null
  # compute budget of a visual experiment, applied after it: quick (tests), cpu (this 2-core
  # machine), faithful (the authors' trunk and steps, for a GPU); null: the experiment's own
  - profile: null
  # a profile's cuts for one task, where it needs its own (configs/budget/<profile>_<env>.yaml,
  # e.g. cpu_traffic: fewer envs and iterations for the 500-step traffic episodes)
  - optional budget: ${profile}_${env}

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

# the networks: configs/model/ (mlp: vector states, everything concatenated; visual: the
# authors' layout on frames and feature maps), e.g. model=visual model.hidden=[64,64]

eval:
  episodes_per_code: 30
  # sampled rollouts: a code that does not select a mode shows as a mixture (code consistency)
  deterministic: false
  # with sampled actions, roll the same scenarios out again with the policy's mean action and
  # add those scores under metrics["mean_action"] (how much of a crash rate is the policy's own
  # exploration noise); infogail-eval --mean-action RUN adds them to a trained run
  mean_action_rollouts: false
  rollouts_during_training: false
  # evaluation envs are seeded with seed + seed_offset (training envs with seed, seed + 1, ...):
  # a large offset evaluates on scenarios no training episode started from
  seed_offset: 0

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

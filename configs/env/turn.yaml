# Take a curve in the inner or the outer lane (paper, section 4.4; highway-env, 2 lanes).
# A task is its module (`task`, the Task class's import path) plus this file.
# Episodes end on a crash or off the road: train with
#   trainer.termination=survival_offset trainer.critic_reward_offset=<c > 0>
# (the algo config, merged after this file, sets trainer.critic_reward_offset: 0.0).
task: infogail_trl.tasks.driving:TurnTask
name: turn
# envs in one env batch (per collector worker): one gymnasium SyncVectorEnv in torchrl's GymWrapper
n_envs: 2
# steps per episode at 10 Hz (sets the scenario's duration)
horizon: 100
# the policy's frame `pixels` (uint8 [3, height, width]); D and Q read `pixels_small`
frame:
  width: 200
  height: 110
small_size: 50
# the policy's and V's input: a frozen ResNet trunk's `features` of `pixels` (null: raw pixels).
# CPU profile (measured in bench/features.py); the authors' (GPU): resnet50, layer3, no resize,
# weights: imagenet (downloaded by torchvision; this machine has no internet: random init)
features:
  arch: resnet18
  layer: layer2
  weights: null
  seed: 0
  resize: [55, 100]
  batch_size: 256
# highway-env config overrides (see infogail_trl/envs/driving.py for the defaults)
scenario: {}
# the scripted expert's per-demonstration parameter ranges, {name: [low, high]}
expert: {}
demos:
  # recorded with the scripted two-mode expert on first use (infogail-record --env turn)
  path: data/demos/turn_e${env.demos.episodes_per_mode}_h${env.horizon}_s${env.demos.seed}.mcap
  episodes_per_mode: 40
  seed: 0
  # labels (not set: executed): the recorded action is the one executed (the expert's command
  # + its OU noise) or, with +env.demos.labels=intended, the command alone (DART-style labels
  # that show the corrections; give such demos another path)

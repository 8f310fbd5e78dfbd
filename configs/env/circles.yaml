# The paper's synthetic 2D task (section 4.1). A task is its module (`task`, the Task class's
# import path) plus this file; nothing else names it.
task: infogail_trl.tasks.circles:CirclesTask
name: circles
# envs in one env batch (per collector worker)
n_envs: 32
horizon: 128
speed: 0.02
start_noise: 0.0
demos:
  # recorded with the scripted three-mode expert on first use (infogail-record), then reused
  path: data/demos/circles_e${env.demos.episodes_per_mode}_h${env.horizon}_s${env.demos.seed}.mcap
  episodes_per_mode: 20
  seed: 123

# The paper's synthetic 2D task (section 4.1).
name: circles
n_envs: 32
horizon: 128
speed: 0.02
start_noise: 0.0
demos:
  # recorded with the scripted three-mode expert on first use (infogail-record), then reused
  path: data/demos/circles_e${env.demos.episodes_per_mode}_h${env.horizon}_s${env.demos.seed}.mcap
  episodes_per_mode: 20
  seed: 123

# @package _global_
# Behaviour cloning baseline on pass: the pass preset (env, networks, demos, split, BC recipe)
# with algo=bc, i.e. its BC initialisation alone (trainer.bc_epochs, no critic, no posterior).
defaults:
  - pass
  - override /algo: bc

name: pass_bc

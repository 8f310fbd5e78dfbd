# @package _global_
# Behaviour cloning baseline on turn: the turn preset (env, networks, demos, split, BC recipe)
# with algo=bc, i.e. its BC initialisation alone (trainer.bc_epochs, no critic, no posterior).
defaults:
  - turn
  - override /algo: bc

name: turn_bc

# One process: torchrl's Collector steps the trainer's own batched env (the default).
kind: single
num_workers: 1

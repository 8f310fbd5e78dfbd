# torchrl's MultiSyncCollector: num_workers processes, each with its own env batch of
# env.n_envs envs (seeded seed + i); a batch holds one episode per env of every worker, so
# trainer.frames_per_batch defaults to num_workers * env.n_envs * env.horizon.
kind: multisync
num_workers: 2

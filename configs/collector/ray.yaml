# torchrl's Ray collector (pip install -e ".[distributed]"): num_workers remote workers.
# address: null starts a local Ray cluster; "auto" or "ray://HOST:10001" joins an existing one.
kind: ray
num_workers: 2
address: null
# more ray.init(...) arguments, e.g. {num_cpus: 4}
ray_init_config: {}

"""Tasks: one module per task, picked by the config's ``env.task`` import path.

A task is a :class:`Task` subclass (env factory, network inputs, expert demonstrations, mode
metrics, figures) plus one config file ``configs/env/<task>.yaml``; the rest of the pipeline is
task-blind. :mod:`infogail_trl.tasks.circles` is the model.

Example:
    >>> from infogail_trl.tasks import load_task
    >>> load_task({"task": "infogail_trl.tasks.circles:CirclesTask", "n_envs": 32,
    ...            "horizon": 128}).inputs.action_dim
    2
"""

from infogail_trl.tasks.base import EnvFactory, Task, TaskInputs, load_task, make_latent

__all__ = ["EnvFactory", "Task", "TaskInputs", "load_task", "make_latent"]

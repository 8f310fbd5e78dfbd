"""infogail_trl.experiment: config -> task, env factory, networks, collector and trainer."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest
import torch

from infogail_trl.experiment import (
    build_collector,
    build_task,
    build_trainer,
    compose_config,
    make_env_fn,
    trainer_config,
)
from infogail_trl.tasks.circles import CirclesTask

SMALL = [
    "env.n_envs=2",
    "env.horizon=16",
    "env.demos.episodes_per_mode=1",
    "trainer.progress_bar=false",
    "device=cpu",
]


def small_cfg(data_root: Path, *extra: str):
    return compose_config("experiment=circles", f"data_root={data_root}", *SMALL, *extra)


def test_task_and_env_factory_from_the_config(tmp_path):
    cfg = small_cfg(tmp_path)
    task = build_task(cfg)
    assert isinstance(task, CirclesTask) and (task.n_envs, task.horizon) == (2, 16)
    make_env = pickle.loads(pickle.dumps(make_env_fn(cfg)))
    env = make_env(5)
    assert env.batch_size == (2,) and env.transform.dim == 3
    assert torch.equal(make_env(5).reset()["latent"], env.reset()["latent"])


def test_frames_per_batch_counts_every_worker(tmp_path):
    assert trainer_config(small_cfg(tmp_path)).frames_per_batch == 2 * 16
    cfg = small_cfg(tmp_path, "collector=multisync")
    assert trainer_config(cfg).frames_per_batch == 2 * 2 * 16
    cfg = small_cfg(tmp_path, "collector=multisync", "++trainer.frames_per_batch=32")
    with pytest.raises(ValueError, match=r"collector.num_workers \* env.n_envs \* env.horizon"):
        trainer_config(cfg)


def test_single_collector_is_the_trainers_own(tmp_path):
    cfg = small_cfg(tmp_path)
    config = trainer_config(cfg)
    assert build_collector(cfg, create_env_fn=make_env_fn(cfg), policy=None, config=config) is None
    with build_trainer(cfg, evaluate=False) as trainer:
        assert trainer.device == torch.device("cpu")
        assert trainer.collect().batch_size == (2, 16)


def test_multisync_collector_from_the_config(tmp_path):
    cfg = small_cfg(tmp_path, "collector=multisync", "trainer.iterations=1")
    with build_trainer(cfg, evaluate=False) as trainer:
        assert type(trainer.collector).__name__ == "MultiSyncCollector"
        batch = trainer.collect()
        assert batch.batch_size == (4, 16)
        codes = batch["latent"]
        assert (codes == codes[:, :1]).all()  # held through each episode
        trainer.train()
        assert trainer.iteration == 1 and trainer.frames == 2 * 4 * 16

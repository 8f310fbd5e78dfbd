"""Devices: ``resolve_device``, the trainer on an explicit device, LatentCode's output device.

The CUDA tests run wherever ``torch.cuda.is_available()`` (skipped on a CPU-only machine): one
training iteration on the GPU, and a save/resume there that matches an uninterrupted run.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, DeviceCastTransform, TransformedEnv

from infogail_trl._device import resolve_device
from infogail_trl.envs import CirclesEnv
from infogail_trl.experiment import build_trainer, compose_config
from infogail_trl.experts import collect_circles_demos
from infogail_trl.trainer import InfoGAILTrainer, TrainerConfig
from infogail_trl.transforms import LatentCode

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.fixture(scope="module")
def demos():
    return collect_circles_demos(episodes_per_mode=2, horizon=32, seed=7)


def small_trainer(demos, device: str, *overrides: str, run_dir=None):
    cfg = compose_config(
        "experiment=circles",
        "data_root=/nonexistent",
        "env.n_envs=4",
        "env.horizon=32",
        "trainer.progress_bar=false",
        "trainer.bc_epochs=1",
        "trainer.critic_steps=2",
        "trainer.posterior_steps=2",
        "++trainer.value_epochs=1",
        "trainer.critic_batch_size=32",
        "trainer.posterior_batch_size=32",
        f"++device={device}",
        *overrides,
    )
    return build_trainer(cfg, expert=demos, evaluate=False, run_dir=run_dir)


def _params(trainer) -> list[torch.Tensor]:
    return [
        p.detach().cpu().clone()
        for m in (trainer.policy, trainer.value, trainer.critic, trainer.posterior)
        for p in m.parameters()
    ]


# ------------------------------------------------------------------ resolve_device


def test_resolve_device_cpu_and_auto(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert TrainerConfig().device == "auto"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device(None) == torch.device("cpu")


@pytest.mark.parametrize("spec", ["gpu", "mps", "tpu:0", "cuda:x", ""])
def test_resolve_device_refuses_unknown_devices(spec):
    with pytest.raises(ValueError, match=r"resolve_device: .*expected one of .*cuda:N"):
        resolve_device(spec)


def test_resolve_device_refuses_missing_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for spec in ("cuda", "cuda:0", "cuda:3"):
        with pytest.raises(RuntimeError, match=rf"'{spec}'.*CUDA is not available"):
            resolve_device(spec)


@cuda
def test_resolve_device_cuda():
    assert resolve_device("auto").type == "cuda"
    assert resolve_device("cuda") == torch.device("cuda", torch.cuda.current_device())
    assert resolve_device("cuda:0") == torch.device("cuda", 0)
    n = torch.cuda.device_count()
    with pytest.raises(RuntimeError, match=f"has {n} CUDA device"):
        resolve_device(f"cuda:{n}")


# ------------------------------------------------------------------ the trainer on a device


def test_trainer_on_explicit_cpu(demos):
    trainer = small_trainer(demos, "cpu")
    assert trainer.device == torch.device("cpu")
    stats = trainer.train_iteration()
    assert torch.isfinite(torch.tensor(stats["loss_critic"]))
    assert all(p.device.type == "cpu" for p in _params(trainer))


def test_trainer_device_argument_overrides_the_config(demos):
    t = small_trainer(demos, "cpu")
    parts = {k: getattr(t, k) for k in ("env", "latent", "policy", "value", "critic", "posterior")}
    config = dataclasses.replace(t.config, device="cuda:99")  # a device no machine has
    assert InfoGAILTrainer(**parts, expert=demos, config=config, device="cpu").device.type == "cpu"
    with pytest.raises(RuntimeError, match="cuda:99"):
        InfoGAILTrainer(**parts, expert=demos, config=config)


def _one_iteration_on(device: str, demos) -> tuple[dict, object]:
    trainer = small_trainer(demos, device)
    trainer.pretrain_bc()
    batch = trainer.collect()
    assert batch.device == trainer.device and batch["latent"].device == trainer.device
    trainer.extend_generated(batch)
    stats = {**trainer.update_critic(), **trainer.update_posterior()}
    stats.update(trainer.compute_rewards(batch))
    stats.update(trainer.update_policy(batch))
    return stats, trainer


@cuda
def test_one_training_iteration_on_cuda(demos):
    stats, trainer = _one_iteration_on("cuda", demos)
    dev = trainer.device
    assert dev.type == "cuda"
    for m in (trainer.policy, trainer.value, trainer.critic, trainer.posterior):
        assert all(p.device == dev for p in m.parameters())
    sample = trainer._sample(trainer.generated_buffer, trainer.generated_keys, 8)
    assert all(v.device == dev for v in sample.values(True, True))
    sample = trainer._sample(trainer.expert_buffer, trainer.critic.in_keys, 8)
    assert all(v.device == dev for v in sample.values(True, True))
    for key in ("loss_critic", "loss_posterior", "reward", "kl", "loss_value"):
        assert torch.isfinite(torch.tensor(stats[key])), key
    # A whole iteration (with the weight push and the logging) also runs.
    trainer.train_iteration()


@cuda
def test_cuda_memmap_buffers(demos, tmp_path):
    trainer = small_trainer(demos, "cuda", "++trainer.buffer_storage=memmap", run_dir=tmp_path)
    trainer.train_iteration()
    sample = trainer._sample(trainer.generated_buffer, trainer.generated_keys, 8)
    assert all(v.device == trainer.device for v in sample.values(True, True))


@cuda
def test_cuda_save_resume_matches_an_uninterrupted_run(demos, tmp_path):
    straight = small_trainer(demos, "cuda", "trainer.checkpoint_every=1", run_dir=tmp_path / "a")
    straight.pretrain_bc()
    straight.train_iteration()
    ckpt = tmp_path / "iteration1.pt"
    (tmp_path / "a" / "checkpoint.pt").rename(ckpt)
    assert torch.load(ckpt, weights_only=False)["rng"]["cuda"] is not None
    straight.train_iteration()

    resumed = small_trainer(demos, "cuda", run_dir=tmp_path / "b")
    resumed.train_iteration()  # diverge first (and move the CUDA generator on)
    torch.cuda.manual_seed_all(12345)
    resumed.load_checkpoint(ckpt)
    resumed.train_iteration()
    for a, b in zip(_params(straight), _params(resumed), strict=True):
        assert torch.equal(a, b)


# ------------------------------------------------------------------ LatentCode and devices


def test_latent_code_writes_on_the_device_of_the_data():
    latent = LatentCode(3, seed=0)
    # Drawn on the CPU, written where the data lives ("meta" stands for another device here).
    td = latent(TensorDict(batch_size=[5], device="meta"))
    assert td["latent"].device.type == "meta" and td["latent"].shape == (5, 3)
    assert latent.sample((2,), device="meta").device.type == "meta"
    with latent.fixed([0.0, 1.0, 0.0]):
        assert latent.sample((2,), device="meta").device.type == "meta"
    # The draws consumed the seeded CPU generator as on the CPU: same stream afterwards.
    ref = LatentCode(3, seed=0)
    ref.sample((5,)), ref.sample((2,))
    assert torch.equal(latent.sample((50,)), ref.sample((50,)))


def test_latent_code_caches_no_device():
    latent = LatentCode(3, seed=0)
    env = TransformedEnv(CirclesEnv(batch_size=4, horizon=8), latent)
    env.rollout(3)
    latent.to(torch.float64).to(torch.float32)  # .to() drops the parent cache and nothing else
    assert not any(isinstance(v, torch.device) for v in vars(latent).values())
    assert env.rollout(3)["latent"].shape == (4, 3, 3)
    # Fixed codes are held on the CPU and moved where they are written.
    with latent.fixed([0.0, 0.0, 1.0]):
        assert latent._fixed.device.type == "cpu"
        out = env.reset()
        assert out["latent"].device == out["observation"].device


def test_latent_code_after_a_device_cast_on_the_cpu():
    # The code is written on the device of the reset output (here the cast's target, the CPU).
    env = TransformedEnv(
        CirclesEnv(batch_size=3, horizon=4), Compose(DeviceCastTransform("cpu"), LatentCode(3))
    )
    assert env.reset()["latent"].device == torch.device("cpu")


@cuda
def test_latent_code_in_an_env_on_cuda_draws_the_cpu_codes():
    def codes(device: str) -> torch.Tensor:
        latent = LatentCode(3, seed=0)
        base = CirclesEnv(batch_size=4, horizon=4, seed=0, device=device)
        env = TransformedEnv(base, latent)
        td = env.rollout(12, break_when_any_done=False)
        assert td["latent"].device == td["observation"].device
        assert td["latent"].device.type == device
        return td["latent"].cpu()

    assert torch.equal(codes("cuda"), codes("cpu"))
    # After a device cast, on a CPU env: the code lands on the cast's device.
    env = TransformedEnv(
        CirclesEnv(batch_size=3, horizon=4),
        Compose(DeviceCastTransform("cuda"), LatentCode(3, seed=0)),
    )
    assert env.reset()["latent"].device.type == "cuda"

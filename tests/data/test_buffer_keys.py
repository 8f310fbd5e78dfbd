"""The trainer's buffers hold what is read: keys from the modules' in_keys (nested included),
bytes per frame, memmap storage, and expert data given as a (memmap) replay buffer."""

from __future__ import annotations

import logging

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, LazyMemmapStorage, LazyTensorStorage, Unbounded
from torchrl.envs import Compose, Transform, TransformedEnv

from infogail_trl.data import demo_replay_buffer, ensure_circles_demos, load_demos
from infogail_trl.data.buffer import bytes_per_frame, make_storage, stored_data
from infogail_trl.envs import CirclesEnv
from infogail_trl.experts import collect_circles_demos
from infogail_trl.modules import make_critic, make_policy, make_posterior, make_value
from infogail_trl.trainer import InfoGAILTrainer, TrainerConfig
from infogail_trl.transforms import LatentCode

FRAME = ("small", "frame")
HORIZON = 16


class Frames(Transform):
    """Writes an 8x8 uint8 frame under ("small", "frame"), a 4-dim "aux" and 32x32 "pixels"."""

    def __init__(self) -> None:
        super().__init__(in_keys=["observation"], out_keys=[FRAME, "aux", "pixels"])

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get("observation")
        level = ((obs[..., :1] + 1) * 100).clamp(0, 255).to(torch.uint8)
        td.set(FRAME, level[..., None, None].expand(*obs.shape[:-1], 3, 8, 8).clone())
        td.set("aux", obs[..., :4].clone())
        td.set("pixels", level[..., None, None].expand(*obs.shape[:-1], 3, 32, 32).clone())
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict, tensordict_reset):
        return self._write(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        b = observation_spec.shape
        observation_spec[FRAME] = Bounded(0, 255, shape=(*b, 3, 8, 8), dtype=torch.uint8)
        observation_spec["aux"] = Unbounded(shape=(*b, 4))
        observation_spec["pixels"] = Bounded(0, 255, shape=(*b, 3, 32, 32), dtype=torch.uint8)
        return observation_spec


def _config(**kwargs) -> TrainerConfig:
    base = dict(
        seed=0,
        frames_per_batch=4 * HORIZON,
        critic_steps=1,
        posterior_steps=1,
        critic_batch_size=16,
        posterior_batch_size=16,
        bc_epochs=1,
        value_epochs=1,
        eval_every=0,
        checkpoint_every=0,
        progress_bar=False,
        device="cpu",
    )
    return TrainerConfig(**{**base, **kwargs})


def _pixel_trainer(*, run_dir=None, **config) -> InfoGAILTrainer:
    """D and Q read the nested frame and aux; the policy and V read the observation."""
    latent = LatentCode(3, seed=0)
    env = TransformedEnv(
        CirclesEnv(batch_size=4, horizon=HORIZON, seed=0), Compose(Frames(), latent)
    )
    image = dict(
        observation_shape=(3, 8, 8),
        observation_key=FRAME,
        aux_dim=4,
        action_dim=2,
        hidden=(16,),
        conv_channels=(4,),
        conv_strides=(2,),
    )
    expert = Frames()(collect_circles_demos(episodes_per_mode=2, horizon=HORIZON, seed=7))
    return InfoGAILTrainer(
        env=env,
        latent=latent,
        policy=make_policy(observation_dim=10, action_dim=2, latent_dim=3, hidden=(16,)),
        value=make_value(observation_dim=10, latent_dim=3, hidden=(16,)),
        critic=make_critic(**image),
        posterior=make_posterior(latent_dim=3, **image),
        expert=expert,
        config=_config(**config),
        run_dir=run_dir,
    )


def _stored_keys(buffer) -> set:
    return set(stored_data(buffer).keys(True, True))


def test_nested_critic_input_is_stored_and_unread_keys_are_not():
    trainer = _pixel_trainer()
    assert set(trainer.generated_keys) == {FRAME, "aux", "action", "latent"}
    stats = trainer.train_iteration()  # the first critic step reads the nested frame
    assert torch.isfinite(torch.tensor(stats["loss_critic"]))
    assert _stored_keys(trainer.generated_buffer) == {FRAME, "aux", "action", "latent"}
    # The expert buffer: what D reads, plus what BC reads (the policy's observation, the action).
    assert _stored_keys(trainer.expert_buffer) == {FRAME, "aux", "action", "observation"}
    trainer.pretrain_bc()


def test_bytes_per_frame_reported_at_start(caplog):
    with caplog.at_level(logging.INFO, logger="infogail_trl.trainer"):
        trainer = _pixel_trainer()
    # uint8 frame 3*8*8 + float aux 4*4 + action 2*4 + code 3*4 (pixels, observation not stored)
    assert trainer.buffer_bytes_per_frame == {"generated": 228, "expert": 192 + 16 + 8 + 40}
    [line] = [r.getMessage() for r in caplog.records if "B/frame" in r.getMessage()]
    assert "228 B/frame" in line and "256 B/frame" in line and "memory on cpu" in line
    trainer.train_iteration()
    assert bytes_per_frame(stored_data(trainer.generated_buffer)) == 228


def test_memmap_buffers_under_the_run_folder_and_resume(tmp_path):
    trainer = _pixel_trainer(run_dir=tmp_path, buffer_storage="memmap")
    assert isinstance(trainer.generated_buffer.storage, LazyMemmapStorage)
    assert isinstance(trainer.expert_buffer.storage, LazyMemmapStorage)
    trainer.train_iteration()
    [gen] = (tmp_path / "buffers").glob("generated-*")
    [exp] = (tmp_path / "buffers").glob("expert-*")
    files = {str(f.relative_to(gen)) for f in gen.rglob("*.memmap")} - {"index.memmap"}
    assert files == {"small/frame.memmap", "aux.memmap", "action.memmap", "latent.memmap"}
    files = {str(f.relative_to(exp)) for f in exp.rglob("*.memmap")} - {"index.memmap"}
    assert files == {"small/frame.memmap", "aux.memmap", "action.memmap", "observation.memmap"}
    ckpt = trainer.save_checkpoint(tmp_path / "checkpoint.pt")
    saved = stored_data(trainer.generated_buffer).clone()
    # (torch's generator is global: the uninterrupted run goes on before the resumed one starts)
    expected = trainer.train_iteration()
    other = _pixel_trainer(run_dir=tmp_path, buffer_storage="memmap")
    other.train_iteration()  # diverge first: the checkpoint must overwrite everything
    other.load_checkpoint(ckpt)
    assert (stored_data(other.generated_buffer) == saved).all()
    # Exact resume: the next iteration is the one the first trainer ran.
    assert other.train_iteration()["loss_value"] == expected["loss_value"]
    for a, b in zip(trainer.policy.parameters(), other.policy.parameters(), strict=True):
        assert torch.equal(a, b)


def _circles_trainer(expert, **config) -> InfoGAILTrainer:
    torch.manual_seed(0)
    latent = LatentCode(3, seed=0)
    env = TransformedEnv(CirclesEnv(batch_size=4, horizon=HORIZON, seed=0), latent)
    return InfoGAILTrainer(
        env=env,
        latent=latent,
        policy=make_policy(observation_dim=10, action_dim=2, latent_dim=3, hidden=(16,)),
        value=make_value(observation_dim=10, latent_dim=3, hidden=(16,)),
        critic=make_critic(observation_dim=10, action_dim=2, hidden=(16,)),
        posterior=make_posterior(observation_dim=10, action_dim=2, latent_dim=3, hidden=(16,)),
        expert=expert,
        config=_config(bc_epochs=2, **config),
    )


def test_expert_as_a_memmap_replay_buffer_gives_the_tensordict_run(tmp_path, caplog):
    path = ensure_circles_demos(
        tmp_path / "c.mcap", episodes_per_mode=2, horizon=HORIZON, speed=0.02, seed=0
    )
    from_td = _circles_trainer(load_demos(path))
    bc_td = from_td.pretrain_bc()
    stats_td = from_td.train_iteration()

    rb = demo_replay_buffer(path, storage="memmap")
    with caplog.at_level(logging.INFO, logger="infogail_trl.trainer"):
        from_rb = _circles_trainer(rb)
    assert from_rb.expert_buffer is rb  # used as given, not copied
    assert "unread keys" in caplog.text and "mode" in caplog.text
    assert from_rb.pretrain_bc() == bc_td  # BC reads the memmap buffer too
    stats_rb = from_rb.train_iteration()
    for key in ("loss_critic", "loss_posterior", "reward", "loss_value"):
        assert stats_rb[key] == stats_td[key], key
    # The expert's mode labels never reach D.
    sample = from_rb._sample(from_rb.expert_buffer, from_rb.critic.in_keys, 8)
    assert set(sample.keys()) == {"observation", "action"}


def test_module_reading_a_key_the_env_does_not_write_is_named():
    latent = LatentCode(3, seed=0)
    env = TransformedEnv(CirclesEnv(batch_size=4, horizon=HORIZON), latent)
    critic = make_critic(observation_dim=10, observation_key=("critic_in", "obs"), action_dim=2)
    with pytest.raises(KeyError, match=r"the critic reads .*critic_in.*obs.*env does not write"):
        InfoGAILTrainer(
            env=env,
            latent=latent,
            policy=make_policy(observation_dim=10, action_dim=2, latent_dim=3),
            value=make_value(observation_dim=10, latent_dim=3),
            critic=critic,
            posterior=make_posterior(observation_dim=10, action_dim=2, latent_dim=3),
            expert=collect_circles_demos(episodes_per_mode=1, horizon=HORIZON),
            config=_config(),
        )


def test_storage_options_are_checked():
    with pytest.raises(ValueError, match="buffer_storage"):
        _config(buffer_storage="tape").validate()
    with pytest.raises(ValueError, match="storage must be one of"):
        make_storage(4, storage="tape")
    with pytest.raises(ValueError, match="memmap storage lives on the CPU"):
        make_storage(4, storage="memmap", device="cuda")
    with pytest.raises(ValueError, match="scratch_dir is only used"):
        make_storage(4, storage="memory", scratch_dir="/tmp")
    assert isinstance(make_storage(4, device="cpu"), LazyTensorStorage)

"""InfoGAILTrainer: the iteration, replay-buffer switch, exact resume, learning, config errors."""

from __future__ import annotations

import pytest
import torch
from omegaconf import DictConfig

from infogail_trl.evaluation import posterior_accuracy
from infogail_trl.experiment import build_trainer, compose_config, trainer_config
from infogail_trl.experts import collect_circles_demos


def make_cfg(*overrides: str) -> DictConfig:
    return compose_config(
        "experiment=circles",
        "data_root=/nonexistent",  # expert data is passed in: nothing is read from disk
        "env.n_envs=8",
        "trainer.progress_bar=false",
        "trainer.bc_epochs=2",
        "++device=cpu",  # exactness on the CPU; tests/test_device.py covers CUDA
        *overrides,
    )


@pytest.fixture(scope="module")
def demos():
    return collect_circles_demos(episodes_per_mode=4, seed=7)


def small_trainer(demos, *overrides: str, run_dir=None):
    cfg = make_cfg(
        "trainer.critic_steps=2",
        "trainer.posterior_steps=2",
        "++trainer.value_epochs=1",
        "trainer.critic_batch_size=64",
        "trainer.posterior_batch_size=64",
        *overrides,
    )
    return build_trainer(cfg, expert=demos, evaluate=False, run_dir=run_dir)


def test_iteration_steps_write_rewards_and_advantages(demos):
    trainer = small_trainer(demos)
    batch = trainer.collect()
    assert batch.shape == (8, 128)
    codes = batch["latent"]
    assert torch.equal(codes, codes[:, :1].expand_as(codes)), "code must be held per episode"
    trainer.extend_generated(batch)
    critic_stats = trainer.update_critic()
    post_stats = trainer.update_posterior()
    assert "loss_critic" in critic_stats and "loss_posterior" in post_stats
    reward_stats = trainer.compute_rewards(batch)
    assert ("next", "env_reward") in batch.keys(True)
    assert reward_stats["reward_info"] < 0  # lambda_info * log Q, with log Q < 0
    policy_stats = trainer.update_policy(batch)
    assert "advantage" in batch.keys() and "value_target" in batch.keys()
    assert policy_stats["kl"] <= trainer.config.max_kl * (1 + 1e-4)
    assert "loss_value" in policy_stats


def test_expert_mode_labels_are_never_used(demos):
    trainer = small_trainer(demos)
    assert "mode" not in trainer.expert_data.keys()
    assert "mode" not in trainer.expert_buffer.sample().keys()


def test_gail_fits_the_posterior_as_a_probe_only(demos):
    gail = small_trainer(demos, "algo=gail")
    assert gail.config.lambda_info == 0
    before = [p.clone() for p in gail.posterior.parameters()]
    batch = gail.collect()
    gail.extend_generated(batch)
    gail.update_critic()
    gail.update_posterior()
    assert any(
        not torch.equal(a, b) for a, b in zip(before, gail.posterior.parameters(), strict=True)
    )
    stats = gail.compute_rewards(batch)
    assert "reward_info" not in stats  # Q is not in GAIL's reward
    assert stats["reward"] == pytest.approx(stats["reward_critic"])


def test_replay_buffer_switch(demos):
    with_rb = small_trainer(demos, "trainer.replay_buffer=true")
    without_rb = small_trainer(demos, "trainer.replay_buffer=false")
    for _ in range(2):
        for trainer in (with_rb, without_rb):
            trainer.extend_generated(trainer.collect())
    frames = with_rb.config.frames_per_batch
    assert len(with_rb.generated_buffer) == 2 * frames  # accumulates across iterations
    assert len(without_rb.generated_buffer) == frames  # only the current batch ("InfoGAIL\RB")


def test_checkpoint_then_resume_gives_the_same_next_iteration(demos, tmp_path):
    torch.manual_seed(0)
    straight = small_trainer(demos, "trainer.checkpoint_every=1", run_dir=tmp_path / "a")
    straight.pretrain_bc()
    straight.train_iteration()
    ckpt = tmp_path / "iteration1.pt"
    (tmp_path / "a" / "checkpoint.pt").rename(ckpt)
    expected = straight.train_iteration()

    resumed = small_trainer(demos, run_dir=tmp_path / "b")
    resumed.train_iteration()  # diverge first: the checkpoint must overwrite everything
    resumed.load_checkpoint(ckpt)
    assert resumed.iteration == 1
    got = resumed.train_iteration()
    for key in ("loss_critic", "loss_posterior", "reward", "kl", "loss_value"):
        assert got[key] == pytest.approx(expected[key], rel=1e-6, abs=1e-9), key
    for a, b in zip(straight.policy.parameters(), resumed.policy.parameters(), strict=True):
        assert torch.equal(a, b)


def test_damaged_checkpoint_names_the_file(demos, tmp_path):
    trainer = small_trainer(demos)
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint.pt"):
        trainer.load_checkpoint(bad)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        trainer.load_checkpoint(tmp_path / "missing.pt")


def test_save_checkpoint_is_atomic(demos, tmp_path, monkeypatch):
    trainer = small_trainer(demos)
    path = trainer.save_checkpoint(tmp_path / "checkpoint.pt")
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(RuntimeError, match="disk full"):
        trainer.save_checkpoint(path)
    assert path.read_bytes() == before  # the earlier checkpoint is intact
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temp file left


def test_short_run_learns_codes_well_above_chance():
    torch.manual_seed(0)
    demos = collect_circles_demos(episodes_per_mode=20, seed=123)
    cfg = make_cfg("env.n_envs=32", "trainer.bc_epochs=20", "trainer.iterations=40", "seed=0")
    trainer = build_trainer(cfg, expert=demos, evaluate=False)
    trainer.pretrain_bc()
    start, _ = posterior_accuracy(trainer.posterior, demos)
    # scored every 10 iterations: a short adversarial run oscillates (measured on an AMD EPYC
    # host, seed 0: 0.725, 0.804, 0.701, 0.549 at 10, 20, 30, 40), and the float kernels of
    # another CPU take another path, so the test asks that the codes be learned at some point
    scores = []
    for _ in range(4):
        trainer.train(trainer.iteration + 10)
        scores.append(posterior_accuracy(trainer.posterior, demos)[0])
    assert start < 0.55  # chance, under the best code-to-mode matching, is about 0.4
    assert max(scores) > 0.7, f"posterior accuracy on expert pairs only reached {scores}"


def test_unknown_trainer_option_is_named():
    cfg = make_cfg("+trainer.critc_lr=1")
    with pytest.raises(KeyError, match="critc_lr"):
        trainer_config(cfg)


def test_unknown_policy_optimizer():
    with pytest.raises(ValueError, match="policy_optimizer"):
        trainer_config(make_cfg("trainer.policy_optimizer=sgd"))


def test_unknown_prior(demos):
    # (unknown tasks are the task loader's to refuse: tests/tasks/)
    with pytest.raises(ValueError, match="unknown prior"):
        build_trainer(make_cfg("latent.prior=dirichlet"), expert=demos, evaluate=False)


def test_expert_with_wrong_key_or_shape(demos):
    with pytest.raises(KeyError, match="observation"):
        small_trainer(demos.exclude("observation"))
    bad = demos.clone()
    bad.set("observation", torch.zeros(*demos.shape, 7))
    with pytest.raises(ValueError, match="observation"):
        small_trainer(bad)


def test_ppo_iteration_runs(demos):
    trainer = small_trainer(demos, "policy_opt=ppo", "trainer.ppo_epochs=1")
    before = [p.clone() for p in trainer.policy.parameters()]
    stats = trainer.train_iteration()
    assert "loss_objective" in stats
    assert any(
        not torch.equal(a, b) for a, b in zip(before, trainer.policy.parameters(), strict=True)
    )


def test_same_seed_same_result_different_seed_differs(demos):
    def first_iteration(seed: int) -> dict:
        trainer = small_trainer(demos, f"seed={seed}")
        trainer.pretrain_bc()
        return trainer.train_iteration()

    a, b, c = first_iteration(3), first_iteration(3), first_iteration(4)
    for key in ("loss_critic", "loss_posterior", "reward", "loss_value"):
        assert a[key] == b[key], key
    assert a["reward"] != c["reward"]


def test_hooks_see_each_iteration(demos):
    trainer = small_trainer(demos)
    seen = []
    trainer.register_hook("after_collect", lambda t, batch: seen.append(("collect", batch.shape)))
    trainer.register_hook(
        "after_rewards",
        lambda t, batch: seen.append(("rewards", "env_reward" in batch["next"].keys())),
    )
    trainer.register_hook(
        "after_iteration", lambda t, stats: seen.append(("iteration", stats["iteration"]))
    )
    trainer.train_iteration()
    assert seen == [("collect", (8, 128)), ("rewards", True), ("iteration", 1)]
    with pytest.raises(ValueError, match="unknown hook"):
        trainer.register_hook("before_everything", print)


# ------------------------------------------------------------------ collector integration


class _Spy:
    """Counts calls of a collector method, then calls through."""

    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.fn(*args, **kwargs)


@pytest.mark.parametrize("policy_opt", ["trpo", "ppo"])
def test_weights_pushed_after_every_policy_change(demos, policy_opt):
    trainer = small_trainer(demos, f"policy_opt={policy_opt}", "++trainer.ppo_epochs=1")
    spy = trainer.collector.update_policy_weights_ = _Spy(trainer.collector.update_policy_weights_)
    trainer.pretrain_bc()
    assert spy.calls == 1
    trainer.train_iteration()
    trainer.train_iteration()
    assert spy.calls == 3


def test_close_and_context_manager_shut_the_collector_down(demos):
    with small_trainer(demos) as trainer:
        spy = trainer.collector.shutdown = _Spy(trainer.collector.shutdown)
        trainer.collect()
    assert spy.calls == 1
    trainer.close()  # idempotent
    assert spy.calls == 1
    with pytest.raises(RuntimeError, match="after close"):
        trainer.collect()


def test_train_shuts_the_collector_down_on_error(demos):
    trainer = small_trainer(demos)
    spy = trainer.collector.shutdown = _Spy(trainer.collector.shutdown)

    def boom(t, batch):
        raise RuntimeError("boom")

    trainer.register_hook("after_collect", boom)
    with pytest.raises(RuntimeError, match="boom"):
        trainer.train(2)
    assert spy.calls == 1


def _worker_env(seed: int):
    from torchrl.envs import TransformedEnv

    from infogail_trl.envs import CirclesEnv
    from infogail_trl.transforms import LatentCode

    return TransformedEnv(CirclesEnv(batch_size=4, horizon=32, seed=seed), LatentCode(3, seed=seed))


def test_multisync_collector_workers_collect_with_the_current_weights(demos):
    import dataclasses
    import functools

    from torchrl.collectors import MultiSyncCollector
    from torchrl.envs.utils import ExplorationType

    from infogail_trl.trainer import InfoGAILTrainer

    template = small_trainer(demos, "env.horizon=32", "env.n_envs=4")
    template.close()
    parts = {k: getattr(template, k) for k in ("env", "latent", "value", "critic", "posterior")}
    policy = template.policy
    initial = {k: v.clone() for k, v in policy.state_dict().items()}
    collector = MultiSyncCollector(
        [functools.partial(_worker_env, 0), functools.partial(_worker_env, 1)],
        policy,
        frames_per_batch=2 * 4 * 32,
        total_frames=-1,
        reset_at_each_iter=True,
        exploration_type=ExplorationType.RANDOM,
    )
    config = dataclasses.replace(template.config, frames_per_batch=2 * 4 * 32)
    with InfoGAILTrainer(
        **parts, policy=policy, expert=demos, config=config, collector=collector
    ) as trainer:
        trainer.pretrain_bc()
        trainer.train_iteration()
        batch = trainer.collect()
        assert batch.numel() == 2 * 4 * 32
        inputs = batch.select("observation", "latent")
        current = policy(inputs.clone())["loc"]
        torch.testing.assert_close(batch["loc"], current, rtol=1e-5, atol=1e-5)
        # The check can fail: the initial weights give other actions.
        now = {k: v.clone() for k, v in policy.state_dict().items()}
        policy.load_state_dict(initial)
        assert not torch.allclose(policy(inputs.clone())["loc"], current, atol=1e-3)
        policy.load_state_dict(now)


def test_invalid_critic_loss_and_reward_pair_is_refused():
    with pytest.raises(ValueError, match="logit"):
        trainer_config(make_cfg("trainer.critic_loss=wgan", "trainer.critic_reward=gan"))


def test_reward_terms_are_each_reported_and_sum_to_the_reward(demos):
    trainer = small_trainer(demos, "trainer.lambda_env=0.5")
    batch = trainer.collect()
    trainer.extend_generated(batch)
    stats = trainer.compute_rewards(batch)
    terms = batch["next", "reward_terms"]
    assert sorted(terms.keys()) == ["critic", "env", "info"]
    total = terms["critic"] + terms["info"] + terms["env"]
    torch.testing.assert_close(batch["next", "reward"], total)
    assert stats["reward_env"] == pytest.approx(0.5 * float(batch["next", "env_reward"].mean()))


def test_normalisation_comes_before_the_survival_offset(demos):
    trainer = small_trainer(
        demos, "trainer.normalize_critic_reward=true", "trainer.critic_reward_offset=2.0"
    )
    batch = trainer.collect()
    trainer.compute_rewards(batch)
    critic_term = batch["next", "reward_terms", "critic"]
    assert float(critic_term.mean()) == pytest.approx(2.0, abs=1e-4)
    assert float(critic_term.std()) == pytest.approx(1.0, abs=1e-2)


def test_terminating_tasks_need_an_explicit_choice(demos):
    cfg = make_cfg()
    config = trainer_config(cfg)
    trainer = small_trainer(demos)
    with pytest.raises(ValueError, match="survival_offset"):
        type(trainer)(
            env=trainer.env,
            latent=trainer.latent,
            policy=trainer.policy,
            value=trainer.value,
            critic=trainer.critic,
            posterior=trainer.posterior,
            expert=demos,
            config=config,
            can_terminate=True,
        )
    with pytest.raises(ValueError, match="critic_reward_offset > 0"):
        trainer_config(make_cfg("++trainer.termination=survival_offset"))
    ok = trainer_config(
        make_cfg("++trainer.termination=survival_offset", "trainer.critic_reward_offset=1.0")
    )
    assert ok.termination == "survival_offset"


def test_early_termination_in_a_batch_is_an_error_when_forbidden(demos):
    trainer = small_trainer(demos)

    def crash(td):
        td["next", "terminated"][0, 5] = True
        return td

    trainer._collector_iter = iter([crash(trainer.collect())])
    with pytest.raises(RuntimeError, match="terminated early"):
        trainer.collect()

"""Tests of CriticReward, PosteriorReward and RewardAugmentation (infogail_trl/transforms)."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, ParallelEnv, RewardScaling, TransformedEnv
from torchrl.envs.utils import check_env_specs

from infogail_trl.envs import CirclesEnv
from infogail_trl.modules import make_critic, make_posterior
from infogail_trl.transforms import (
    CONVENTIONS,
    CriticReward,
    LatentCode,
    PosteriorReward,
    RewardAugmentation,
    critic_reward,
)

HORIZON = 6


def _nets(seed: int = 0, discrete: bool = True):
    torch.manual_seed(seed)
    critic = make_critic(observation_dim=10, action_dim=2, hidden=(16,))
    posterior = make_posterior(
        observation_dim=10, action_dim=2, latent_dim=3, hidden=(16,), discrete=discrete
    )
    return critic, posterior


def _score(critic, td: TensorDict) -> torch.Tensor:
    with torch.no_grad():
        return critic(td.select("observation", "action").clone())["critic_score"]


def _log_q(posterior, td: TensorDict) -> torch.Tensor:
    with torch.no_grad():
        logits = posterior(td.select("observation", "action").clone())["posterior_logits"]
    return (logits.log_softmax(-1) * td["latent"]).sum(-1, keepdim=True)


def _full_env(
    batch: int = 3,
    *,
    convention: str = "wgan",
    env_reward: float | None = None,
    seed: int = 0,
) -> TransformedEnv:
    """Circles + LatentCode + (optional constant env reward) + the three reward transforms."""
    critic, posterior = _nets(seed)
    parts = [LatentCode(3, seed=seed)]
    if env_reward is not None:  # CirclesEnv's reward is 0: give it a constant one
        parts.append(RewardScaling(loc=env_reward, scale=1.0))
    parts += [
        CriticReward(critic, convention=convention, scale=2.0, offset=0.5),
        PosteriorReward(posterior, coef=0.3),
        RewardAugmentation(coef=0.7),
    ]
    return TransformedEnv(CirclesEnv(batch_size=batch, horizon=HORIZON), Compose(*parts))


def _offline_batch(n: int = 32, *, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        observation=torch.randn(n, 10, generator=g),
        action=torch.randn(n, 2, generator=g),
        latent=torch.eye(3)[torch.randint(3, (n,), generator=g)],
        next=TensorDict(reward=torch.randn(n, 1, generator=g), batch_size=[n]),
        batch_size=[n],
    )


# ------------------------------------------------------------------ specs


@pytest.mark.parametrize("batch", [1, 4])
def test_specs_each_transform_alone(batch):
    critic, posterior = _nets()
    for transform in (
        CriticReward(critic),
        PosteriorReward(posterior),
        RewardAugmentation(coef=0.5),
    ):
        env = TransformedEnv(
            CirclesEnv(batch_size=batch, horizon=HORIZON),
            Compose(LatentCode(3, seed=0), transform),
        )
        check_env_specs(env)
        assert env.observation_spec["env_reward"].shape == (batch, 1)
        assert env.reward_spec.shape == (batch, 1)
        td = env.rollout(HORIZON)
        assert td["next", "env_reward"].shape == (batch, HORIZON, 1)
        assert not td["next", "reward"].requires_grad


@pytest.mark.parametrize("batch", [1, 4])
@pytest.mark.parametrize("convention", CONVENTIONS)
def test_specs_all_transforms(batch, convention):
    check_env_specs(_full_env(batch, convention=convention, env_reward=1.0))


def test_specs_parallel_env():
    penv = ParallelEnv(2, functools.partial(_full_env, 2, env_reward=1.0), mp_start_method="fork")
    try:
        check_env_specs(penv)
        td = penv.rollout(HORIZON)
        assert td["next", "reward"].shape == (2, 2, HORIZON, 1)
        assert torch.equal(td["next", "env_reward"], torch.ones(2, 2, HORIZON, 1))
    finally:
        penv.close()


# ------------------------------------------------------------------ values


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_in_env_reward_matches_offline_and_manual(convention):
    env = _full_env(4, convention=convention, env_reward=1.5)
    td = env.rollout(2 * HORIZON, break_when_any_done=False)
    critic = env.transform[2].critic
    posterior = env.transform[3].posterior
    d = _score(critic, td)
    r_d = -d if convention in ("wgan", "gan_logit") else -torch.log(torch.sigmoid(d))
    manual = 2.0 * r_d + 0.5 + 0.3 * _log_q(posterior, td) + 0.7 * 1.5
    torch.testing.assert_close(td["next", "reward"], manual, atol=1e-5, rtol=1e-5)
    assert torch.equal(td["next", "env_reward"], torch.full((4, 2 * HORIZON, 1), 1.5))
    # The same transforms on the collected batch (offline path) give the same reward.
    offline = td.clone()
    offline["next", "reward"] = torch.zeros_like(offline["next", "reward"])  # overwritten
    for t in env.transform[2:]:
        offline = t(offline)
    torch.testing.assert_close(offline["next", "reward"], td["next", "reward"])
    # Offline on a fresh batch with only the env reward (the trainer's path).
    fresh = td.clone()
    fresh["next", "reward"] = fresh["next", "env_reward"]
    del fresh["next", "env_reward"]
    for t in env.transform[2:]:
        fresh = t(fresh)
    torch.testing.assert_close(fresh["next", "reward"], td["next", "reward"])
    torch.testing.assert_close(fresh["next", "env_reward"], td["next", "env_reward"])


def test_offline_uses_the_current_critic():
    critic, _ = _nets()
    batch = _offline_batch()
    before = CriticReward(critic)(batch.clone())["next", "reward"]
    with torch.no_grad():
        for p in critic.parameters():
            p.add_(0.5)
    after = CriticReward(critic)(batch.clone())["next", "reward"]
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, -_score(critic, batch))


def test_wgan_and_gan_conventions_scale_offset():
    critic, _ = _nets()
    batch = _offline_batch()
    d = _score(critic, batch)
    wgan = CriticReward(critic, convention="wgan")(batch.clone())["next", "reward"]
    torch.testing.assert_close(wgan, -d)
    gan = CriticReward(critic, convention="gan")(batch.clone())["next", "reward"]
    torch.testing.assert_close(gan, -torch.log(torch.sigmoid(d)))
    assert (gan > 0).all()
    affine = CriticReward(critic, scale=0.1, offset=2.0)(batch.clone())["next", "reward"]
    torch.testing.assert_close(affine, 2.0 - 0.1 * d)
    # The reward is higher where D is lower (D scores "generated" high).
    score = torch.linspace(-3, 3, 7)
    for convention in CONVENTIONS:
        r = critic_reward(score, convention=convention)
        assert (r[1:] < r[:-1]).all()
    # A large logit stays finite in the GAN convention.
    assert torch.isfinite(critic_reward(torch.tensor([-100.0, 100.0]), convention="gan")).all()


def test_critic_reward_keeps_env_reward_and_is_idempotent():
    critic, _ = _nets()
    batch = _offline_batch()
    env_r = batch["next", "reward"].clone()
    t = CriticReward(critic)
    once = t(batch.clone())
    twice = t(once.clone())
    assert torch.equal(once["next", "env_reward"], env_r)
    assert torch.equal(twice["next", "env_reward"], env_r)
    torch.testing.assert_close(twice["next", "reward"], once["next", "reward"])


def test_reward_augmentation_adds_lambda0_env_reward():
    critic, _ = _nets()
    batch = _offline_batch()
    env_r = batch["next", "reward"].clone()
    out = RewardAugmentation(coef=0.25)(CriticReward(critic)(batch.clone()))
    torch.testing.assert_close(out["next", "reward"], -_score(critic, batch) + 0.25 * env_r)
    assert torch.equal(out["next", "env_reward"], env_r)
    # In an env: the kept env reward is the base reward; augmentation adds coef times it.
    env = TransformedEnv(
        CirclesEnv(batch_size=2, horizon=HORIZON),
        Compose(
            LatentCode(3, seed=0),
            RewardScaling(loc=2.0, scale=1.0),
            CriticReward(critic, offset=-1.0),
            RewardAugmentation(coef=0.5),
        ),
    )
    td = env.rollout(HORIZON)
    torch.testing.assert_close(td["next", "reward"], -_score(critic, td) - 1.0 + 0.5 * 2.0)
    assert torch.equal(td["env_reward"][:, 0], torch.zeros(2, 1))  # reset: nothing received
    assert torch.equal(td["next", "env_reward"], torch.full((2, HORIZON, 1), 2.0))


def test_posterior_reward_adds_coef_log_q():
    _, posterior = _nets()
    batch = _offline_batch()
    base = batch["next", "reward"].clone()
    out = PosteriorReward(posterior, coef=0.4)(batch.clone())
    torch.testing.assert_close(out["next", "reward"], base + 0.4 * _log_q(posterior, batch))
    assert (out["next", "reward"] < base).all()  # log Q < 0
    # coef = 0 (GAIL): the reward is unchanged.
    zero = PosteriorReward(posterior, coef=0.0)(batch.clone())
    torch.testing.assert_close(zero["next", "reward"], base)
    # A better match of code and posterior gives a higher reward.
    logits = posterior(batch.select("observation", "action").clone())["posterior_logits"]
    best, worst = batch.clone(), batch.clone()
    best["latent"] = torch.eye(3)[logits.argmax(-1)]
    worst["latent"] = torch.eye(3)[logits.argmin(-1)]
    t = PosteriorReward(posterior, coef=1.0)
    assert (t(best)["next", "reward"] > t(worst)["next", "reward"]).all()


def test_posterior_reward_continuous_code():
    _, posterior = _nets(discrete=False)
    batch = _offline_batch()
    batch["latent"] = torch.randn(32, 3)
    base = batch["next", "reward"].clone()
    out = PosteriorReward(posterior, coef=0.5)(batch.clone())
    with torch.no_grad():
        q = posterior(batch.select("observation", "action").clone())
    dist = torch.distributions.Normal(q["posterior_loc"], q["posterior_scale"])
    log_q = dist.log_prob(batch["latent"]).sum(-1, keepdim=True)
    torch.testing.assert_close(out["next", "reward"], base + 0.5 * log_q)


def test_batch_of_trajectories():
    critic, posterior = _nets()
    env = _full_env(3)
    td = env.rollout(HORIZON)  # [3, HORIZON]
    td["next", "reward"] = td["next", "env_reward"]
    del td["next", "env_reward"]
    out = PosteriorReward(posterior, coef=1.0)(CriticReward(critic)(td))
    assert out["next", "reward"].shape == (3, HORIZON, 1)
    torch.testing.assert_close(out["next", "reward"], -_score(critic, td) + _log_q(posterior, td))


# ------------------------------------------------------------------ errors


def test_missing_keys_errors():
    critic, posterior = _nets()
    batch = _offline_batch()
    no_action = batch.exclude("action")
    with pytest.raises(KeyError, match=r"CriticReward.*action"):
        CriticReward(critic)(no_action.clone())
    with pytest.raises(KeyError, match=r"PosteriorReward: the posterior needs.*action"):
        PosteriorReward(posterior)(no_action.clone())
    with pytest.raises(KeyError, match=r"PosteriorReward: the posterior needs.*latent"):
        PosteriorReward(posterior)(batch.exclude("latent"))
    for t in (CriticReward(critic), PosteriorReward(posterior), RewardAugmentation(coef=1.0)):
        with pytest.raises(KeyError, match="no 'next' entry"):
            t(batch.exclude("next"))
        with pytest.raises(KeyError, match=r"no reward under 'reward'"):
            t(batch.exclude(("next", "reward")))
    # A failed call leaves the batch untouched (no half-written env_reward).
    failed = no_action.clone()
    with pytest.raises(KeyError):
        CriticReward(critic)(failed)
    assert "env_reward" not in failed["next"].keys()


def test_bad_arguments():
    critic, _ = _nets()
    with pytest.raises(ValueError, match=r"unknown convention 'lsgan'.*wgan.*gan"):
        CriticReward(critic, convention="lsgan")
    with pytest.raises(ValueError, match="unknown convention"):
        critic_reward(torch.zeros(1), convention="lsgan")
    with pytest.raises(TypeError, match="log_prob"):
        PosteriorReward(critic)

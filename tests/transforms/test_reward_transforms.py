"""Tests of the reward terms CriticReward, PosteriorReward, RewardAugmentation (transforms)."""

from __future__ import annotations

import functools
import itertools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, ParallelEnv, RewardScaling, TransformedEnv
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


def _terms(critic, posterior):
    return [
        CriticReward(critic, convention="gan", scale=2.0, offset=0.5),
        PosteriorReward(posterior, coef=0.3),
        RewardAugmentation(coef=0.7),
    ]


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


class BoundedRewardEnv(EnvBase):
    """A tiny env whose reward spec is Bounded in [-1, 1] (the mean action, clipped)."""

    def __init__(self, batch: int = 2) -> None:
        super().__init__(batch_size=torch.Size([batch]))
        self.observation_spec = Composite(observation=Unbounded((batch, 10)), shape=(batch,))
        self.action_spec = Bounded(-1.0, 1.0, (batch, 2))
        self.reward_spec = Bounded(-1.0, 1.0, (batch, 1))

    def _reset(self, tensordict):
        return TensorDict(observation=torch.randn(*self.batch_size, 10), batch_size=self.batch_size)

    def _step(self, tensordict):
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            observation=torch.randn(*self.batch_size, 10),
            reward=tensordict["action"].mean(-1, keepdim=True),
            done=done,
            terminated=done.clone(),
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        torch.manual_seed(seed)


# ------------------------------------------------------------------ specs


@pytest.mark.parametrize("batch", [1, 4])
def test_specs_each_transform_alone(batch):
    critic, posterior = _nets()
    for transform in _terms(critic, posterior):
        env = TransformedEnv(
            CirclesEnv(batch_size=batch, horizon=HORIZON),
            Compose(LatentCode(3, seed=0), transform),
        )
        check_env_specs(env)
        assert env.observation_spec["env_reward"].shape == (batch, 1)
        assert env.observation_spec["reward_terms", transform.term_key].shape == (batch, 1)
        assert env.reward_spec.shape == (batch, 1)
        td = env.rollout(HORIZON)
        assert td["next", "env_reward"].shape == (batch, HORIZON, 1)
        assert not td["next", "reward"].requires_grad


@pytest.mark.parametrize("batch", [1, 4])
@pytest.mark.parametrize("convention", CONVENTIONS)
def test_specs_all_transforms(batch, convention):
    check_env_specs(_full_env(batch, convention=convention, env_reward=1.0))


def test_specs_bounded_env_reward():
    """The reward after a term is Unbounded: check_env_specs passes on a Bounded-reward env."""
    check_env_specs(BoundedRewardEnv())
    critic, posterior = _nets()
    with torch.no_grad():  # a critic whose scores are far outside the env's reward bounds
        critic.module.mlp[-1].bias.fill_(-30.0)
    for parts in [[t] for t in _terms(critic, posterior)] + [_terms(critic, posterior)]:
        env = TransformedEnv(BoundedRewardEnv(), Compose(LatentCode(3, seed=0), *parts))
        check_env_specs(env)
        assert isinstance(env.full_reward_spec["reward"], Unbounded)
        assert isinstance(env.observation_spec["env_reward"], Unbounded)
    td = env.rollout(HORIZON)
    assert (td["next", "reward"].abs() > 1).all()
    assert (td["next", "env_reward"].abs() <= 1).all()


def test_specs_parallel_env():
    penv = ParallelEnv(2, functools.partial(_full_env, 2, env_reward=1.0), mp_start_method="fork")
    try:
        check_env_specs(penv)
        td = penv.rollout(HORIZON)
        assert td["next", "reward"].shape == (2, 2, HORIZON, 1)
        assert torch.equal(td["next", "env_reward"], torch.ones(2, 2, HORIZON, 1))
    finally:
        penv.close()


# ------------------------------------------------------------------ composition


def test_all_orders_give_the_same_reward_offline():
    critic, posterior = _nets()
    batch = _offline_batch()
    env_r = batch["next", "reward"].clone()
    rewards = []
    for order in itertools.permutations(_terms(critic, posterior)):
        out = batch.clone()
        for t in order:
            out = t(out)
        rewards.append(out["next", "reward"])
        assert torch.equal(out["next", "env_reward"], env_r)
    assert all(torch.equal(r, rewards[0]) for r in rewards)
    d = _score(critic, batch)
    manual = 2.0 * torch.nn.functional.softplus(-d) + 0.5 + 0.3 * _log_q(posterior, batch)
    torch.testing.assert_close(rewards[0], manual + 0.7 * env_r)


def test_all_orders_give_the_same_reward_in_env():
    rewards = []
    for order in itertools.permutations(range(3)):
        critic, posterior = _nets()
        terms = _terms(critic, posterior)
        env = TransformedEnv(
            CirclesEnv(batch_size=2, horizon=HORIZON),
            Compose(
                LatentCode(3, seed=0),
                RewardScaling(loc=1.5, scale=1.0),
                *(terms[i] for i in order),
            ),
        )
        env.set_seed(0)
        rewards.append(env.rollout(HORIZON, break_when_any_done=False)["next", "reward"])
    assert all(torch.equal(r, rewards[0]) for r in rewards)


def test_env_reward_counts_only_through_augmentation():
    critic, posterior = _nets()
    batch = _offline_batch()
    env_r = batch["next", "reward"].clone()
    info = PosteriorReward(posterior, coef=0.4)(batch.clone())
    torch.testing.assert_close(info["next", "reward"], 0.4 * _log_q(posterior, batch))
    assert torch.equal(info["next", "reward_terms", "info"], info["next", "reward"])
    aug = RewardAugmentation(coef=0.5)(batch.clone())
    torch.testing.assert_close(aug["next", "reward"], 0.5 * env_r)
    both = RewardAugmentation(coef=0.25)(CriticReward(critic)(batch.clone()))
    torch.testing.assert_close(both["next", "reward"], -_score(critic, batch) + 0.25 * env_r)


def test_reapplying_a_term_replaces_it_never_doubles_it():
    """A second application of a term is idempotent (a no-op with the same networks)."""
    critic, posterior = _nets()
    batch = _offline_batch()
    env_r = batch["next", "reward"].clone()
    once = batch.clone()
    for t in _terms(critic, posterior):
        once = t(once)
    for t in _terms(critic, posterior):
        twice = t(once.clone())
        assert torch.equal(twice["next", "reward"], once["next", "reward"]), t
        assert torch.equal(twice["next", "env_reward"], env_r)
    # After a critic update, re-scoring replaces the critic term only (the trainer's path).
    with torch.no_grad():
        for p in critic.parameters():
            p.add_(0.5)
    rescored = CriticReward(critic, convention="gan", scale=2.0, offset=0.5)(once.clone())
    new_critic = 2.0 * torch.nn.functional.softplus(-_score(critic, batch)) + 0.5
    torch.testing.assert_close(rescored["next", "reward_terms", "critic"], new_critic)
    torch.testing.assert_close(
        rescored["next", "reward"],
        new_critic + 0.3 * _log_q(posterior, batch) + 0.7 * env_r,
    )


def test_a_term_twice_in_one_env_is_refused():
    critic, posterior = _nets()
    env = TransformedEnv(
        CirclesEnv(batch_size=2, horizon=HORIZON),
        Compose(LatentCode(3, seed=0), PosteriorReward(posterior), PosteriorReward(posterior)),
    )
    with pytest.raises(ValueError, match=r"PosteriorReward: the reward term.*'info'.*already"):
        check_env_specs(env)
    # Two terms of the same kind under different names both count.
    env = TransformedEnv(
        CirclesEnv(batch_size=2, horizon=HORIZON),
        Compose(
            LatentCode(3, seed=0),
            PosteriorReward(posterior, coef=0.5),
            PosteriorReward(posterior, coef=0.25, term_key="info_2"),
        ),
    )
    td = env.rollout(HORIZON)
    torch.testing.assert_close(td["next", "reward"], 0.75 * _log_q(posterior, td))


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
    # The same transforms on the collected batch (offline path) give the same reward (up to the
    # rounding of a network run on [4, T] pairs instead of [4] per step).
    offline = td.clone()
    offline["next", "reward"] = torch.zeros_like(offline["next", "reward"])  # overwritten
    for t in env.transform[2:]:
        offline = t(offline)
    torch.testing.assert_close(offline["next", "reward"], td["next", "reward"])
    # Offline on a fresh batch with only the env reward (the trainer's path).
    fresh = td.clone()
    fresh["next", "reward"] = fresh["next", "env_reward"]
    del fresh["next", "env_reward"]
    del fresh["next", "reward_terms"]
    for t in env.transform[2:]:
        fresh = t(fresh)
    assert torch.equal(fresh["next", "reward"], offline["next", "reward"])
    assert torch.equal(fresh["next", "env_reward"], td["next", "env_reward"])


def test_reset_states_carry_zero_terms():
    td = _full_env(2, env_reward=2.0).rollout(HORIZON)
    for key in ("env_reward", ("reward_terms", "critic"), ("reward_terms", "env")):
        assert torch.equal(td[key][:, 0], torch.zeros(2, 1)), key
    assert torch.equal(td["reward_terms", "env"][:, 1:], torch.full((2, HORIZON - 1, 1), 1.4))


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


def test_normalize_before_the_affine_map_keeps_the_offset():
    critic, _ = _nets()
    batch = _offline_batch(64).reshape(4, 16)
    out = CriticReward(critic, scale=0.1, offset=2.0, normalize=True)(batch.clone())
    r = out["next", "reward"]
    torch.testing.assert_close(r.mean(), torch.tensor(2.0))  # the "stay alive" constant stays
    torch.testing.assert_close(r.std(), torch.tensor(0.1), atol=1e-6, rtol=1e-4)
    d = _score(critic, batch)
    torch.testing.assert_close(r, 2.0 + 0.1 * (-d - (-d).mean()) / ((-d).std() + 1e-8))
    # Inside an env the batch of one step is too small to standardise over: refused.
    env = TransformedEnv(
        CirclesEnv(batch_size=2, horizon=HORIZON),
        Compose(LatentCode(3, seed=0), CriticReward(critic, normalize=True)),
    )
    with pytest.raises(ValueError, match=r"normalize=True.*collected batch"):
        env.rollout(2)


def test_posterior_reward_continuous_code():
    _, posterior = _nets(discrete=False)
    batch = _offline_batch()
    batch["latent"] = torch.randn(32, 3)
    out = PosteriorReward(posterior, coef=0.5)(batch.clone())
    with torch.no_grad():
        q = posterior(batch.select("observation", "action").clone())
    dist = torch.distributions.Normal(q["posterior_loc"], q["posterior_scale"])
    log_q = dist.log_prob(batch["latent"]).sum(-1, keepdim=True)
    torch.testing.assert_close(out["next", "reward"], 0.5 * log_q)


def test_posterior_reward_prefers_the_code_q_recognises():
    _, posterior = _nets()
    batch = _offline_batch()
    assert (PosteriorReward(posterior)(batch.clone())["next", "reward"] < 0).all()  # log Q < 0
    assert torch.equal(
        PosteriorReward(posterior, coef=0.0)(batch.clone())["next", "reward"],
        torch.zeros(32, 1),
    )
    logits = posterior(batch.select("observation", "action").clone())["posterior_logits"]
    best, worst = batch.clone(), batch.clone()
    best["latent"] = torch.eye(3)[logits.argmax(-1)]
    worst["latent"] = torch.eye(3)[logits.argmin(-1)]
    t = PosteriorReward(posterior, coef=1.0)
    assert (t(best)["next", "reward"] > t(worst)["next", "reward"]).all()


def test_batch_of_trajectories():
    critic, posterior = _nets()
    td = _full_env(3).rollout(HORIZON)  # [3, HORIZON]
    td["next", "reward"] = td["next", "env_reward"]
    td = td.exclude(("next", "env_reward"), ("next", "reward_terms"))
    out = PosteriorReward(posterior, coef=1.0)(CriticReward(critic)(td))
    assert out["next", "reward"].shape == (3, HORIZON, 1)
    torch.testing.assert_close(out["next", "reward"], -_score(critic, td) + _log_q(posterior, td))


# ------------------------------------------------------------------ outside modules


class _Net(torch.nn.Module):
    def __init__(self, out: int, *, with_code: bool = False) -> None:
        super().__init__()
        self.with_code = with_code
        self.lin = torch.nn.Linear(12 + 3 * with_code, out)

    def forward(self, *xs: torch.Tensor) -> torch.Tensor:
        return self.lin(torch.cat(xs, -1))


def test_posterior_reward_takes_a_plain_module_with_logits():
    torch.manual_seed(0)
    q = TensorDictModule(_Net(3), in_keys=["observation", "action"], out_keys=["my_logits"])
    batch = _offline_batch()
    out = PosteriorReward(q, coef=0.3, logits_key="my_logits")(batch.clone())
    with torch.no_grad():
        logits = q(batch.select("observation", "action").clone())["my_logits"]
    expected = 0.3 * (batch["latent"] * logits.log_softmax(-1)).sum(-1, keepdim=True)
    torch.testing.assert_close(out["next", "reward"], expected)
    # ...in an env too, with the critic reward, any order.
    critic, _ = _nets()
    env = TransformedEnv(
        CirclesEnv(batch_size=2, horizon=HORIZON),
        Compose(
            LatentCode(3, seed=0),
            PosteriorReward(q, coef=0.3, logits_key="my_logits"),
            CriticReward(critic),
        ),
    )
    check_env_specs(env)
    td = env.rollout(HORIZON)
    torch.testing.assert_close(
        td["next", "reward_terms", "info"],
        0.3
        * (td["latent"] * q(td.select("observation", "action"))["my_logits"].log_softmax(-1))
        .sum(-1, keepdim=True)
        .detach(),
    )


def test_posterior_reward_takes_a_module_that_writes_log_q():
    """A continuous-code posterior that scores the code itself (reads the latent)."""
    torch.manual_seed(0)

    class GaussianQ(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.loc = torch.nn.Linear(12, 3)

        def forward(self, observation, action, latent):
            loc = self.loc(torch.cat([observation, action], -1))
            return torch.distributions.Normal(loc, 1.0).log_prob(latent).sum(-1, keepdim=True)

    q = TensorDictModule(
        GaussianQ(), in_keys=["observation", "action", "latent"], out_keys=["log_q"]
    )
    batch = _offline_batch()
    batch["latent"] = torch.randn(32, 3)
    out = PosteriorReward(q, coef=2.0, log_prob_key="log_q")(batch.clone())
    with torch.no_grad():
        expected = 2.0 * q(batch.select("observation", "action", "latent"))["log_q"]
    torch.testing.assert_close(out["next", "reward"], expected)


# ------------------------------------------------------------------ errors


def test_shape_and_key_mismatches_name_transform_module_key_shape():
    critic, posterior = _nets()
    batch = _offline_batch()
    four = TensorDictModule(_Net(4), in_keys=["observation", "action"], out_keys=["logits"])
    with pytest.raises(
        ValueError,
        match=r"PosteriorReward: the posterior TensorDictModule\(in_keys=\['observation', "
        r"'action'\], out_keys=\['logits'\]\) wrote 'logits' of shape \(32, 4\); expected "
        r"\(32, 3\).*'latent'",
    ):
        PosteriorReward(four, logits_key="logits")(batch.clone())
    two = TensorDictModule(_Net(2), in_keys=["observation", "action"], out_keys=["score"])
    with pytest.raises(
        ValueError,
        match=r"CriticReward: the critic TensorDictModule.*wrote 'score' of shape \(32, 2\); "
        r"expected \(32, 1\)",
    ):
        CriticReward(two)(batch.clone())
    # In an env the mismatch is caught on the first step, with the same message.
    env = TransformedEnv(
        CirclesEnv(batch_size=2, horizon=HORIZON),
        Compose(LatentCode(3, seed=0), PosteriorReward(four, logits_key="logits")),
    )
    with pytest.raises(ValueError, match=r"PosteriorReward: the posterior.*expected \(2, 3\)"):
        env.rollout(2)
    no_action = batch.exclude("action")
    with pytest.raises(KeyError, match=r"CriticReward: the critic TensorDictModule.*\['action'\]"):
        CriticReward(critic)(no_action.clone())
    with pytest.raises(KeyError, match=r"PosteriorReward: the posterior Posterior.*\['action'\]"):
        PosteriorReward(posterior)(no_action.clone())
    with pytest.raises(KeyError, match=r"PosteriorReward: the posterior.*needs \['latent'\]"):
        PosteriorReward(posterior)(batch.exclude("latent"))
    for t in _terms(critic, posterior):
        with pytest.raises(KeyError, match="no 'next' entry"):
            t(batch.exclude("next"))
        with pytest.raises(KeyError, match=r"no reward under 'reward'"):
            t(batch.exclude(("next", "reward")))
    # A failed call leaves the batch untouched (no half-written env_reward).
    failed = no_action.clone()
    with pytest.raises(KeyError):
        CriticReward(critic)(failed)
    assert set(failed["next"].keys()) == {"reward"}


def test_bad_arguments():
    critic, posterior = _nets()
    with pytest.raises(ValueError, match=r"unknown convention 'lsgan'.*wgan.*gan"):
        CriticReward(critic, convention="lsgan")
    with pytest.raises(ValueError, match="unknown convention"):
        critic_reward(torch.zeros(1), convention="lsgan")
    with pytest.raises(ValueError, match=r"CriticReward: the critic.*does not write.*'nope'"):
        CriticReward(critic, score_key="nope")
    with pytest.raises(TypeError, match="PosteriorReward: the posterior must be a TensorDict"):
        PosteriorReward(torch.nn.Linear(2, 3))
    # A module that does not write the key it would be read from: refused when built.
    with pytest.raises(ValueError, match=r"PosteriorReward: .*does not write 'posterior_logits'"):
        PosteriorReward(critic)
    with pytest.raises(ValueError, match="not both"):
        PosteriorReward(posterior, logits_key="posterior_logits", log_prob_key="lp")

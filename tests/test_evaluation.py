"""infogail_trl.evaluation: matching, circle fit, mode metrics, rollouts, figures, report."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import TransformedEnv

from infogail_trl.envs import CirclesEnv
from infogail_trl.evaluation import (
    DEGENERATE_RADIUS,
    REQUIRED_METRICS,
    circle_mode_metrics,
    compare_figure,
    evaluate_circles,
    fit_circle,
    posterior_accuracy,
    rollout_codes,
    trajectory_figure,
    trajectory_positions,
    write_report,
)
from infogail_trl.experts import DEFAULT_CIRCLE_MODES, collect_circles_demos
from infogail_trl.modules import make_policy, make_posterior
from infogail_trl.transforms import LatentCode

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def demos() -> TensorDict:
    return collect_circles_demos(episodes_per_mode=8, horizon=128, seed=0)


class LabelPosterior:
    """A 'posterior' that reads the true label and relabels it: ``predict = perm[mode]``."""

    def __init__(self, perm: list[int], latent_dim: int | None = None) -> None:
        self.perm = torch.tensor(perm)
        if latent_dim is not None:
            self.latent_dim = latent_dim

    def predict(self, td: TensorDictBase) -> torch.Tensor:
        return self.perm[td["mode"]]


class RandomPosterior:
    def __init__(self, num_codes: int, seed: int = 0) -> None:
        self.num_codes = num_codes
        self.generator = torch.Generator().manual_seed(seed)

    def predict(self, td: TensorDictBase) -> torch.Tensor:
        return torch.randint(0, self.num_codes, td.batch_size, generator=self.generator)


# ------------------------------------------------------------------ posterior accuracy


@pytest.mark.parametrize("perm", [[0, 1, 2], [2, 0, 1], [1, 2, 0], [2, 1, 0]])
def test_posterior_accuracy_permuted_labels(demos, perm):
    acc, code_to_mode = posterior_accuracy(LabelPosterior(perm), demos)
    assert acc == 1.0
    for mode, code in enumerate(perm):
        assert code_to_mode[code] == mode


def test_posterior_accuracy_flat_and_more_codes_than_modes(demos):
    # 5 codes for 3 modes: codes 3 and 4 are never predicted and stay unmatched.
    acc, code_to_mode = posterior_accuracy(
        LabelPosterior([4, 0, 2], latent_dim=5), demos.reshape(-1)
    )
    assert acc == 1.0
    assert code_to_mode == [1, -1, 2, -1, 0]


def test_posterior_accuracy_fewer_codes_than_modes(demos):
    # Modes 0 and 1 collapse on code 0: at best 2 of 3 equally sized modes are right.
    acc, code_to_mode = posterior_accuracy(LabelPosterior([0, 0, 1]), demos)
    assert acc == pytest.approx(2 / 3)
    assert code_to_mode[1] == 2 and code_to_mode[0] in (0, 1)


def test_posterior_accuracy_random_is_chance(demos):
    acc, _ = posterior_accuracy(RandomPosterior(3), demos, num_codes=3)
    # Best matching of random predictions is slightly above 1/3 on 3072 pairs.
    assert 1 / 3 - 0.02 < acc < 1 / 3 + 0.05


def test_posterior_accuracy_real_posterior_and_errors(demos):
    q = make_posterior(observation_dim=10, action_dim=2, latent_dim=3)
    acc, code_to_mode = posterior_accuracy(q, demos)
    assert 0.0 <= acc <= 1.0 and len(code_to_mode) == 3
    with pytest.raises(KeyError, match="label"):
        posterior_accuracy(q, demos, mode_key="label")
    with pytest.raises(ValueError, match="outside"):
        posterior_accuracy(LabelPosterior([0, 1, 5]), demos, num_codes=3)
    with pytest.raises(TypeError, match="predict"):
        posterior_accuracy(object(), demos)


# ------------------------------------------------------------------ circle fit


def test_fit_circle_recovers_noisy_circle():
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1.5 * math.pi, 100)
    centres = torch.tensor([[0.3, -0.7], [-2.0, 1.0]])
    radii = torch.tensor([0.25, 1.5])
    pts = centres[:, None] + radii[:, None, None] * torch.stack([t.cos(), t.sin()], -1)
    pts = pts + 0.005 * torch.randn(pts.shape, generator=g)
    centre, radius, res = fit_circle(pts)
    assert centre.shape == (2, 2) and radius.shape == (2,) and res.shape == (2,)
    torch.testing.assert_close(centre, centres, atol=0.01, rtol=0)
    torch.testing.assert_close(radius, radii, atol=0.01, rtol=0)
    assert (res > 0.002).all() and (res < 0.01).all()


def test_fit_circle_degenerate_lines():
    t = torch.arange(50.0)[:, None]
    line = torch.cat([t * 0.02, 0.3 - t * 0.01], -1)
    point = torch.zeros(50, 2)
    centre, radius, res = fit_circle(torch.stack([line, point]))
    assert torch.isfinite(centre).all() and torch.isfinite(radius).all()
    assert torch.isfinite(res).all()
    assert (radius == DEGENERATE_RADIUS).all()
    assert res.max() < 1e-5
    with pytest.raises(ValueError, match=r"\[\.\.\., T, 2\]"):
        fit_circle(torch.zeros(4, 3))


# ------------------------------------------------------------------ mode metrics


def test_expert_trajectories_reproduce_all_modes(demos):
    positions, mode = trajectory_positions(demos), demos["mode"][:, 0]
    assert positions.shape == (24, 129, 2)
    m = circle_mode_metrics(positions, mode, DEFAULT_CIRCLE_MODES, num_codes=3)
    assert m["modes_reproduced"] == 3
    assert m["code_consistency"] == 1.0
    assert m["code_to_mode"] == [0, 1, 2]
    assert m["none_share"] == 0.0
    assert m["circle_fit_error"] < 0.02
    json.dumps(m)  # plain python values only

    # Relabelled codes: the matching undoes the permutation.
    perm = torch.tensor([1, 2, 0])
    m = circle_mode_metrics(positions, perm[mode], num_codes=3)
    assert m["code_consistency"] == 1.0 and m["modes_reproduced"] == 3
    assert m["code_to_mode"] == [2, 0, 1]


def test_gail_like_mixture_is_near_chance(demos):
    positions, mode = trajectory_positions(demos), demos["mode"][:, 0]
    # Every code runs the same mixture: within each mode, episode j gets code j % 3, so each
    # code holds equally many episodes of every mode.
    assert mode.tolist() == [0] * 8 + [1] * 8 + [2] * 8
    code = (torch.arange(24) % 8) % 3
    m = circle_mode_metrics(positions, code, num_codes=3)
    assert 1 / 3 - 1e-6 <= m["code_consistency"] <= 0.5
    assert m["modes_reproduced"] == 0
    # Trajectories themselves are still good circles: the fit error does not see the codes.
    assert m["circle_fit_error"] < 0.02


def test_straight_lines_are_none():
    t = torch.arange(129.0)[None, :, None] * 0.02
    headings = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, -0.8]])[:, None]
    lines = t * headings  # [3, 129, 2]
    m = circle_mode_metrics(lines, torch.arange(3), num_codes=3)
    assert m["none_share"] == 1.0
    assert m["trajectory_mode"] == [-1, -1, -1]
    assert m["modes_reproduced"] == 0 and m["code_consistency"] == 0.0
    assert m["code_to_mode"] == [-1, -1, -1]
    assert math.isfinite(m["circle_fit_error"]) and m["circle_fit_error"] > 0.1


def test_wrong_circle_is_none_and_fit_error_grows(demos):
    # A circle of radius 0.3 centred at (0.3, 0): no expert mode within tolerance 0.5? Its error
    # to small_left is (|(0.3,-0.2)| + 0.1) / 0.2 > 2, so it is "none"; fit error is large.
    t = torch.linspace(0, 2 * math.pi, 129)
    wrong = torch.stack([0.3 - 0.3 * t.cos(), 0.3 * t.sin()], -1)[None].expand(3, -1, -1)
    m = circle_mode_metrics(wrong, torch.arange(3), num_codes=3)
    assert m["none_share"] == 1.0
    expert = circle_mode_metrics(trajectory_positions(demos), demos["mode"][:, 0], num_codes=3)
    assert m["circle_fit_error"] > 5 * expert["circle_fit_error"]


def test_circle_mode_metrics_errors():
    pos = torch.zeros(4, 10, 2)
    with pytest.raises(ValueError, match="code_index"):
        circle_mode_metrics(pos, torch.arange(3), num_codes=3)
    with pytest.raises(ValueError, match="num_codes=2"):
        circle_mode_metrics(pos, torch.arange(4), num_codes=2)
    with pytest.raises(ValueError, match=r"\[n_traj, T, 2\]"):
        circle_mode_metrics(torch.zeros(4, 10), torch.arange(4), num_codes=4)


# ------------------------------------------------------------------ rollouts


def test_rollout_codes_shapes_and_fixed_codes():
    steps, per_code = 16, 2
    latent = LatentCode(3, seed=0)
    calls: list[int] = []

    def factory(n: int) -> TransformedEnv:
        calls.append(n)
        return TransformedEnv(CirclesEnv(batch_size=n, horizon=steps), latent)

    policy = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
    codes = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.0]])
    rng_before = torch.random.get_rng_state()
    td = rollout_codes(
        policy, factory, latent, codes=codes, episodes_per_code=per_code, steps=steps, seed=3
    )
    assert torch.equal(torch.random.get_rng_state(), rng_before)
    assert calls == [6]
    assert td.batch_size == (6, steps)
    assert td["observation"].shape == (6, steps, 10) and td["action"].shape == (6, steps, 2)
    assert td["code_index"].dtype == torch.long
    assert td["code_index"][:, 0].tolist() == [0, 0, 1, 1, 2, 2]
    expected = codes[td["code_index"]]
    assert torch.equal(td["latent"], expected)
    assert torch.equal(td["next", "latent"], expected)
    assert latent._fixed is None  # the code is released after the rollout
    # Deterministic: the two rollouts of a code agree (mean action, no start noise).
    torch.testing.assert_close(td["action"][0], td["action"][1])
    assert not torch.allclose(td["action"][0], td["action"][2])
    assert trajectory_positions(td).shape == (6, steps + 1, 2)


def test_rollout_codes_fresh_latent_and_errors():
    latent = LatentCode(3)
    # A factory that builds its own LatentCode: the env's one is fixed.
    factory = lambda n: TransformedEnv(CirclesEnv(batch_size=n, horizon=8), LatentCode(3))  # noqa: E731
    policy = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
    td = rollout_codes(
        policy,
        factory,
        latent,
        codes=torch.eye(3),
        episodes_per_code=1,
        steps=8,
        deterministic=False,
    )
    assert torch.equal(td["latent"], torch.eye(3)[:, None].expand(3, 8, 3))
    with pytest.raises(ValueError, match=r"\[num_codes, 3\]"):
        rollout_codes(policy, factory, latent, codes=torch.eye(2), episodes_per_code=1, steps=8)
    bare = lambda n: CirclesEnv(batch_size=n, horizon=8)  # noqa: E731
    with pytest.raises(ValueError, match="LatentCode"):
        rollout_codes(policy, bare, latent, codes=torch.eye(3), episodes_per_code=1, steps=8)


def test_evaluate_circles_json(demos):
    latent = LatentCode(3)
    factory = lambda n: TransformedEnv(CirclesEnv(batch_size=n, horizon=32), LatentCode(3))  # noqa: E731
    policy = make_policy(observation_dim=10, action_dim=2, latent_dim=3)
    posterior = make_posterior(observation_dim=10, action_dim=2, latent_dim=3)
    m = evaluate_circles(
        policy=policy,
        posterior=posterior,
        env_factory=factory,
        latent=latent,
        expert=demos,
        episodes_per_code=2,
        steps=32,
    )
    for key in (*REQUIRED_METRICS, "circle_fit_error", "code_to_mode"):
        assert key in m
    assert isinstance(m["posterior_accuracy"], float)
    assert len(m["code_to_mode"]) == 3 and len(m["trajectory_mode"]) == 6
    json.loads(json.dumps(m, allow_nan=False))
    bc = evaluate_circles(
        policy=policy,
        posterior=None,
        env_factory=factory,
        latent=latent,
        expert=demos,
        episodes_per_code=1,
        steps=32,
        return_positions=True,
    )
    assert bc["posterior_accuracy"] is None
    assert bc["positions"].shape == (3, 33, 2)


# ------------------------------------------------------------------ figures and report


def test_figures_are_png(tmp_path, demos):
    pos, mode = trajectory_positions(demos), demos["mode"][:, 0]
    one = trajectory_figure(pos, mode, tmp_path / "sub" / "expert.png", title="Expert")
    assert one.read_bytes().startswith(PNG_MAGIC) and one.stat().st_size > 1000
    straight = torch.arange(129.0)[None, :, None] * 0.01 * torch.ones(3, 1, 2)
    many = compare_figure(
        [("Expert", pos, mode, "mode"), ("BC", straight, torch.arange(3)), ("InfoGAIL", pos, mode)],
        tmp_path / "figure2.png",
    )
    assert many.read_bytes().startswith(PNG_MAGIC) and many.stat().st_size > 1000
    with pytest.raises(ValueError, match="panel 1"):
        compare_figure([("a", pos, mode), ("b", pos, mode[:2])], tmp_path / "bad.png")


def test_write_report(tmp_path, demos):
    metrics = circle_mode_metrics(trajectory_positions(demos), demos["mode"][:, 0], num_codes=3)
    metrics.update(posterior_accuracy=0.98, extra=torch.tensor(0.5), bad=float("nan"))
    fig = trajectory_figure(
        trajectory_positions(demos), demos["mode"][:, 0], tmp_path / "figures" / "expert.png"
    )
    report = write_report(
        tmp_path,
        metrics=metrics,
        config_yaml="seed: 0\nalgo: infogail\n",
        figures=[fig],
        title="Circles",
    )
    loaded = json.loads((tmp_path / "metrics.json").read_text())
    for key in REQUIRED_METRICS:
        assert key in loaded
    assert loaded["posterior_accuracy"] == 0.98 and loaded["modes_reproduced"] == 3
    assert loaded["extra"] == 0.5 and loaded["bad"] is None
    text = report.read_text()
    assert text.startswith("# Circles")
    assert "| code_consistency | 1 |" in text
    assert "figures/expert.png" in text and "algo: infogail" in text
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    with pytest.raises(KeyError, match="code_consistency"):
        write_report(tmp_path, metrics={"posterior_accuracy": 1.0, "modes_reproduced": 3})

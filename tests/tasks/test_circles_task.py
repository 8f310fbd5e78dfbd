"""The circles task through the Task interface: env factory, inputs, demos, metrics, figures."""

from __future__ import annotations

import pickle

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from infogail_trl.evaluation import circle_mode_metrics, trajectory_positions
from infogail_trl.experts import DEFAULT_CIRCLE_MODES, collect_circles_demos
from infogail_trl.tasks import EnvFactory, Task, TaskInputs, load_task, make_latent
from infogail_trl.tasks.circles import CirclesTask
from infogail_trl.transforms import LatentCode

CONFIG = {
    "task": "infogail_trl.tasks.circles:CirclesTask",
    "name": "circles",
    "n_envs": 4,
    "horizon": 16,
    "speed": 0.02,
    "start_noise": 0.01,
    "demos": {"path": "demos/circles.mcap", "episodes_per_mode": 2, "seed": 3},
}
LATENT = {"dim": 3, "prior": "categorical", "probs": None}


def test_load_task_from_the_import_path():
    task = load_task(CONFIG)
    assert isinstance(task, CirclesTask) and task.name == "circles"
    assert (task.n_envs, task.horizon, task.can_terminate) == (4, 16, False)
    assert task.inputs == TaskInputs(action_dim=2, observation_shape=(10,))
    assert task.demo_keys() == ["observation", "action", "mode"]


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        (None, "import path"),
        ("infogail_trl.tasks.circles.CirclesTask", "import path"),
        ("infogail_trl.tasks.nope:CirclesTask", "cannot import"),
        ("infogail_trl.tasks.circles:HISTORY", "not a Task subclass"),
    ],
)
def test_load_task_errors(spec, match):
    with pytest.raises(ValueError, match=match):
        load_task({**CONFIG, "task": spec})


def test_task_config_needs_sizes():
    with pytest.raises(KeyError, match="n_envs"):
        CirclesTask({"horizon": 8})
    with pytest.raises(ValueError, match="env.horizon"):
        CirclesTask({"n_envs": 2, "horizon": 0})


def test_env_factory_pickles_and_seeds_env_and_code():
    task = load_task(CONFIG)
    factory = task.env_factory(LATENT)
    assert isinstance(factory, EnvFactory) and factory.batch_size == 4
    factory = pickle.loads(pickle.dumps(factory))
    env = factory(7)
    check_env_specs(env)
    a, b, c = factory(7).rollout(16), factory(7).rollout(16), factory(8).rollout(16)
    # the same seed: the same start noise and codes; another seed: other ones
    assert torch.equal(a["observation"][:, 0], b["observation"][:, 0])
    assert torch.equal(a["latent"], b["latent"])
    assert not torch.equal(a["observation"][:, 0], c["observation"][:, 0])
    lat = [factory(s).reset()["latent"].argmax(-1).tolist() for s in range(6)]
    assert len({tuple(x) for x in lat}) > 1  # the code's seed comes from the factory
    assert task.env_factory(LATENT, batch_size=2)(0).batch_size == (2,)


def test_make_env_holds_the_given_latent():
    task = load_task(CONFIG)
    latent = make_latent(LATENT, seed=0)
    env = task.make_env(batch_size=3, seed=0, latent=latent)
    assert env.transform is latent and env.batch_size == (3,)
    with latent.fixed(latent.one_hot(2)):
        assert (env.reset()["latent"].argmax(-1) == 2).all()


def test_demos_recorded_on_first_use(tmp_path):
    task = load_task(CONFIG)
    path = task.demo_path(data_root=tmp_path)
    assert path == tmp_path / "demos" / "circles.mcap" and not path.exists()
    demos = task.load_demos(data_root=tmp_path)
    assert path.is_file()
    assert demos.batch_size == (3 * 2 * 16,)
    assert {"observation", "action", "mode", "episode"} <= set(demos.keys())
    mtime = path.stat().st_mtime_ns
    again = task.load_demos(data_root=tmp_path)  # reused, not re-recorded
    assert path.stat().st_mtime_ns == mtime and torch.equal(again["action"], demos["action"])
    with pytest.raises(ValueError, match="episodes_per_mode"):
        other = {**CONFIG, "demos": {**CONFIG["demos"], "episodes_per_mode": 3}}
        load_task(other).load_demos(data_root=tmp_path)


def test_mode_metrics_trajectories_and_figures(tmp_path):
    task = CirclesTask({**CONFIG, "horizon": 128})
    demos = collect_circles_demos(episodes_per_mode=2, horizon=128)
    demos.set("code_index", demos["mode"])
    code_index = demos["mode"][:, 0]
    m = task.mode_metrics(demos, code_index, 3)
    expected = circle_mode_metrics(
        trajectory_positions(demos), code_index, DEFAULT_CIRCLE_MODES, num_codes=3
    )
    assert m == expected and m["modes_reproduced"] == 3
    saved = task.trajectories(demos)
    assert sorted(saved) == ["code_index", "positions"]
    assert saved["positions"].shape == (6, 129, 2)
    assert saved["code_index"].tolist() == [0, 0, 1, 1, 2, 2]
    (fig,) = task.figures(saved, out_dir=tmp_path / "figures", label="infogail")
    assert fig == tmp_path / "figures" / "trajectories.png" and fig.stat().st_size > 1000
    out = task.compare_figure(
        expert=demos.reshape(-1).set("episode", torch.arange(6).repeat_interleave(128)),
        runs=[("A", saved), ("B", saved)],
        out=tmp_path / "compare.png",
        expert_per_mode=1,
    )
    assert out.stat().st_size > 1000


def test_a_task_must_implement_the_interface():
    class Half(Task):
        @property
        def inputs(self) -> TaskInputs:
            return TaskInputs(action_dim=1, observation_shape=(1,))

    with pytest.raises(TypeError, match="abstract"):
        Half({"n_envs": 1, "horizon": 1})
    with pytest.raises(ValueError, match=r"\(d,\) or \(C, H, W\)"):
        TaskInputs(action_dim=1, observation_shape=(2, 3))
    latent = LatentCode(2)
    assert make_latent({"dim": 2}).dim == latent.dim

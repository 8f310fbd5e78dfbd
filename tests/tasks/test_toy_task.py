"""A task defined entirely here (env, expert, task class, config) trains and evaluates through the
same experiment / CLI code as circles: adding a task is one module and one config."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from infogail_trl import load_run
from infogail_trl.cli.evaluate import evaluate_run, metrics_table
from infogail_trl.cli.train import run_training
from infogail_trl.data import DemoWriter
from infogail_trl.evaluation import code_mode_metrics, find_latent
from infogail_trl.experiment import build_networks, compose_config, trainer_config
from infogail_trl.tasks import Task, TaskInputs


class LineEnv(EnvBase):
    """A point on a line: observation (x, t / horizon), action in [-1, 1] moves x by 0.1 a."""

    _has_dynamic_specs = False

    def __init__(self, *, batch_size: int, horizon: int, seed: int = 0, device=None) -> None:
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.horizon = horizon
        shape = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*shape, 2), device=self.device), shape=shape
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*shape, 1), device=self.device)
        self.reward_spec = Unbounded(shape=(*shape, 1), device=self.device)
        flag = Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=shape
        )
        self._x = torch.zeros(batch_size, device=self.device)
        self._t = torch.zeros(batch_size, device=self.device)

    def _obs(self) -> torch.Tensor:
        return torch.stack([self._x, self._t / self.horizon], -1)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._x = torch.zeros_like(self._x)
        self._t = torch.zeros_like(self._t)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=self._obs(), done=done, terminated=done.clone(), truncated=done.clone(),
            batch_size=self.batch_size, device=self.device,
        )  # fmt: skip

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._x = self._x + 0.1 * tensordict["action"][..., 0].clamp(-1, 1)
        self._t = self._t + 1
        truncated = (self._t >= self.horizon)[:, None]
        return TensorDict(
            observation=self._obs(), reward=torch.zeros(*self.batch_size, 1, device=self.device),
            done=truncated, terminated=torch.zeros_like(truncated), truncated=truncated,
            batch_size=self.batch_size, device=self.device,
        )  # fmt: skip

    def _set_seed(self, seed: int | None) -> None:
        pass


class LineTask(Task):
    """Two expert modes: walk right (mode 0) or left (mode 1); a rollout's mode is its end side."""

    @property
    def inputs(self) -> TaskInputs:
        return TaskInputs(action_dim=1, observation_shape=(2,))

    def make_base_env(self, *, batch_size: int, seed: int, device=None) -> EnvBase:
        return LineEnv(batch_size=batch_size, horizon=self.horizon, seed=seed, device=device)

    def ensure_demos(self, path: Path) -> Path:
        if path.exists():
            return path
        path.parent.mkdir(parents=True, exist_ok=True)
        t = torch.arange(self.horizon, dtype=torch.float32)
        with DemoWriter(path, metadata={"mode_names": ["right", "left"]}) as writer:
            for mode in (0, 1) * int(self.config["demos"]["episodes_per_mode"]):
                sign = 1.0 if mode == 0 else -1.0  # the expert: always full speed one way
                episode = TensorDict(
                    observation=torch.stack([0.1 * sign * t, t / self.horizon], -1),
                    action=torch.full((self.horizon, 1), sign),
                    mode=torch.full((self.horizon,), mode),
                    batch_size=[self.horizon],
                )
                writer.write_episode(episode)
        return path

    def mode_metrics(self, rollout, code_index, num_codes) -> dict[str, Any]:
        end = rollout["next", "observation"][:, -1, 0]
        mode = torch.where(end > 0.2, 0, torch.where(end < -0.2, 1, -1))
        return code_mode_metrics(mode, code_index, num_codes=num_codes, num_modes=2)


TOY_ENV = f"""
task: {LineTask.__module__}:LineTask
name: line
n_envs: 4
horizon: 8
demos:
  path: data/demos/line.mcap
  episodes_per_mode: 4
"""
OVERRIDES = [
    "latent.dim=2",
    "trainer.iterations=2",
    "trainer.bc_epochs=1",
    "trainer.critic_steps=1",
    "trainer.posterior_steps=1",
    "trainer.critic_batch_size=16",
    "trainer.posterior_batch_size=16",
    "trainer.replay_buffer_size=64",
    "++trainer.value_epochs=1",
    "trainer.progress_bar=false",
    "eval.episodes_per_code=3",
]


def toy_config(data_root: Path):
    cfg = compose_config(f"data_root={data_root}", *OVERRIDES)
    cfg.env = OmegaConf.create(TOY_ENV)  # the task's one config file
    return cfg


def test_toy_env_specs():
    check_env_specs(LineEnv(batch_size=3, horizon=4))


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("toy")
    run_training(toy_config(root), root / "run")
    return root / "run"


def test_toy_task_trains_through_the_cli_code(toy_run):
    metrics = json.loads((toy_run / "metrics.json").read_text())
    assert metrics["name"] == "line_infogail" and metrics["iterations"] == 2
    assert metrics["env_frames"] == 2 * 4 * 8
    assert metrics["num_codes"] == 2 and metrics["num_modes"] == 2
    assert metrics["steps"] == 8 and metrics["episodes_per_code"] == 3
    assert 0.5 <= metrics["posterior_accuracy"] <= 1.0  # best matching of 2 codes
    assert "circle_fit_error" not in metrics
    assert (toy_run.parent / "data" / "demos" / "line.mcap").is_file()
    assert torch.load(toy_run / "eval_trajectories.pt")["code_index"].tolist() == [0] * 3 + [1] * 3
    assert "line_infogail" in (toy_run / "report.md").read_text()


def test_mean_action_rollouts_add_their_own_scores_and_keep_the_sampled_ones(toy_run):
    from infogail_trl.experiment import evaluate_policy

    stored = json.loads((toy_run / "metrics.json").read_text())
    (toy_run / "metrics.json").write_text(json.dumps({**stored, "progress_stages": [0, 2]}))
    sampled = evaluate_run(toy_run, episodes_per_code=2)
    both = evaluate_run(toy_run, episodes_per_code=2, mean_action=True)
    assert {k: v for k, v in both.items() if k != "mean_action"} == sampled
    assert both["progress_stages"] == [0, 2]  # a training's key survives the re-evaluation
    run = load_run(toy_run)
    run.config.eval.episodes_per_code = 2
    run.config.eval.deterministic = True
    alone = evaluate_policy(run.config, policy=run.policy, posterior=None,
                            expert=run.expert(), task=run.task)  # fmt: skip
    assert both["mean_action"] == {k: v for k, v in alone.items() if not k.startswith("posterior")}
    assert both["mean_action"]["deterministic"] is True and sampled["deterministic"] is False
    assert json.loads((toy_run / "metrics.json").read_text())["mean_action"] == both["mean_action"]
    assert "mean_action" not in evaluate_run(toy_run, episodes_per_code=2)  # never carried over


def test_toy_networks_come_from_the_task_inputs(tmp_path):
    nets = build_networks(toy_config(tmp_path))
    td = TensorDict(observation=torch.zeros(5, 2), latent=torch.eye(2)[[0, 1, 0, 1, 0]],
                    batch_size=[5])  # fmt: skip
    assert nets.policy(td)["action"].shape == (5, 1)
    assert trainer_config(toy_config(tmp_path)).frames_per_batch == 4 * 8


def test_toy_run_evaluates_and_loads(toy_run):
    metrics = evaluate_run(toy_run, episodes_per_code=2)
    assert metrics["episodes_per_code"] == 2 and metrics["iterations"] == 2
    assert "| infogail | 0 |" in metrics_table([toy_run])
    run = load_run(toy_run)
    assert isinstance(run.task, LineTask)
    envs = [run.make_env(batch_size=2, code=run.latent.one_hot(k)) for k in (0, 1, 0)]
    with set_exploration_type(ExplorationType.RANDOM):
        rollouts = [env.rollout(8, run.policy) for env in envs]
    for k, td in zip((0, 1, 0), rollouts, strict=True):
        assert (td["latent"].argmax(-1) == k).all() and td["action"].shape == (2, 8, 1)
    latent = find_latent(envs[0])
    with latent.fixed(latent.one_hot(1)):
        assert (envs[0].reset()["latent"].argmax(-1) == 1).all()

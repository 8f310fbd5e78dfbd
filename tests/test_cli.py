"""infogail-train / infogail-eval and load_run, end to end at a tiny budget."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from infogail_trl import load_run
from infogail_trl.cli import evaluate
from infogail_trl.cli.train import CONFIG_DIR, run_training

TINY = [
    "env.n_envs=4",
    "env.demos.episodes_per_mode=2",
    "trainer.iterations=2",
    "trainer.bc_epochs=2",
    "trainer.critic_steps=1",
    "trainer.posterior_steps=1",
    "++trainer.value_epochs=1",
    "trainer.progress_bar=false",
    "trainer.checkpoint_every=1",
    "eval.episodes_per_code=2",
]


def compose_cfg(experiment: str, data_root: Path, *extra: str):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(
            "config",
            overrides=[f"experiment={experiment}", f"data_root={data_root}", *TINY, *extra],
        )


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for experiment in ("circles", "circles_gail", "circles_bc"):
        cfg = compose_cfg(experiment, root)
        run_training(cfg, root / experiment)
        out[experiment] = root / experiment
    return out


def test_run_folder_is_complete(runs):
    run = runs["circles"]
    for name in ("config.yaml", "checkpoint.pt", "metrics.json", "report.md"):
        assert (run / name).is_file(), name
    assert (run / "figures" / "trajectories.png").stat().st_size > 1000
    assert any((run / "logs").rglob("*.csv")), "the CSV logger wrote nothing"
    metrics = json.loads((run / "metrics.json").read_text())
    for key in ("posterior_accuracy", "modes_reproduced", "code_consistency"):
        assert key in metrics
    assert metrics["iterations"] == 2
    assert metrics["env_frames"] == 2 * 4 * 128
    # the expert demos were recorded as MCAP under data_root on first use
    assert list((run.parent / "data" / "demos").glob("*.mcap"))


def test_bc_and_gail_runs(runs):
    bc = json.loads((runs["circles_bc"] / "metrics.json").read_text())
    assert bc["iterations"] == 0 and bc["posterior_accuracy"] is None
    gail = json.loads((runs["circles_gail"] / "metrics.json").read_text())
    assert gail["algo"] == "gail"


def test_load_run_gives_the_policy_and_an_env_factory(runs):
    run = load_run(runs["circles"])
    env = run.make_env(batch_size=3)
    with run.latent.fixed(run.latent.one_hot(1)):
        rollout = env.rollout(5, run.policy)
    assert rollout["action"].shape == (3, 5, 2)
    assert torch.equal(rollout["latent"][..., 1], torch.ones(3, 5))
    state = torch.load(runs["circles"] / "checkpoint.pt", weights_only=False)
    for a, b in zip(run.policy.state_dict().values(), state["policy"].values(), strict=True):
        assert torch.equal(a, b)


def test_load_run_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a run folder"):
        load_run(tmp_path)


def test_eval_compare_and_table(runs, tmp_path, capsys):
    assert evaluate.main([str(runs["circles"])]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "posterior_accuracy" in printed[str(runs["circles"])]
    out = tmp_path / "figure2.png"
    order = ["circles_bc", "circles_gail", "circles"]
    assert evaluate.main(["--compare", *(str(runs[k]) for k in order), "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    assert evaluate.main(["--table", *(str(runs[k]) for k in order)]) == 0
    table = capsys.readouterr().out
    assert "| infogail | 0 |" in table and "gail mean" in table


def test_eval_of_a_missing_run_fails_cleanly(tmp_path, capsys):
    assert evaluate.main([str(tmp_path / "nope")]) == 2
    assert "not a run folder" in capsys.readouterr().err


def test_console_script_with_hydra_overrides(tmp_path):
    """The real entry point: hydra parses the overrides and writes the run folder."""
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "infogail_trl.cli.train",
        "experiment=circles",
        "policy_opt=ppo",
        f"data_root={tmp_path}",
        f"hydra.run.dir={run_dir}",
        "logger.backend=none",
        *TINY,
        "++trainer.ppo_epochs=1",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads((run_dir / "metrics.json").read_text())["iterations"] == 2


def test_console_script_rejects_an_unknown_option(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "infogail_trl.cli.train",
        "experiment=circles",
        f"data_root={tmp_path}",
        f"hydra.run.dir={tmp_path / 'run'}",
        "+trainer.lamda_info=1",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0
    assert "lamda_info" in done.stderr

"""infogail-train / infogail-eval and load_run, end to end at a tiny budget."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl import load_run
from infogail_trl.cli import evaluate
from infogail_trl.cli.train import (
    ResumeConfigError,
    check_resume_config,
    config_differences,
    run_training,
)
from infogail_trl.evaluation import find_latent
from infogail_trl.experiment import compose_config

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
    return compose_config(f"experiment={experiment}", f"data_root={data_root}", *TINY, *extra)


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


def test_load_run_gives_the_policy_and_fresh_envs(runs):
    run = load_run(runs["circles"])
    assert run.task.name == "circles"
    envs = [run.make_env(batch_size=3, code=run.latent.one_hot(k)) for k in (1, 2)]
    envs.append(run.make_env(batch_size=2))  # any number of times, any batch size
    with set_exploration_type(ExplorationType.RANDOM):  # sampled actions, as the metrics
        rollouts = [env.rollout(5, run.policy) for env in envs]
    assert rollouts[0]["action"].shape == (3, 5, 2)
    assert torch.equal(rollouts[0]["latent"][..., 1], torch.ones(3, 5))
    assert torch.equal(rollouts[1]["latent"][..., 2], torch.ones(3, 5))
    assert rollouts[2]["latent"].shape == (2, 5, 3)
    latent = find_latent(envs[2])
    with latent.fixed(latent.one_hot(0)):
        assert (envs[2].rollout(3, run.policy)["latent"].argmax(-1) == 0).all()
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


def test_eval_feedback_table(runs, capsys):
    """Circles' expert steers by its position: its action follows observation[0]."""
    run = str(runs["circles"])
    assert evaluate.main(["--feedback", "observation:0:0.5", run, str(runs["circles_bc"])]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith(f"| {run} |")]
    assert len(rows) == 1
    cells = [float(c) for c in rows[0].strip(" |").split(" | ")[1:]]
    assert len(cells) == 6 and all(-1.0 <= c <= 1.0 for c in cells[:2]) and cells[0] != 0.0
    with pytest.raises(SystemExit):
        evaluate.main(["--feedback", "observation:first:0.5", run])
    assert "KEY:INDEX:SHIFT" in capsys.readouterr().err
    assert evaluate.main(["--feedback", "aux:0:0.1", run]) == 2
    assert "no key 'aux'" in capsys.readouterr().err


def test_eval_fit_table(runs, capsys):
    """BC on circles fits its demonstrations' actions better than their mean does (R^2 > 0)."""
    run = str(runs["circles_bc"])
    assert evaluate.main(["--fit", run]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith(f"| {run} |")]
    assert [r.split(" | ")[1] for r in rows] == ["train"]  # circles holds no pairs out
    cells = rows[0].strip(" |").split(" | ")
    assert int(cells[2]) > 0 and len(cells) == 3 + 2 * 2
    assert max(float(cells[4]), float(cells[6])) > 0.0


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


def _train_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "infogail_trl.cli.train", *args]


def _steps(csv: Path) -> list[int]:
    return [int(line.split(",")[0]) for line in csv.read_text().splitlines()]


def test_resume_as_written_continues_in_its_folder(runs, tmp_path):
    """`infogail-train experiment=circles resume=.../checkpoint.pt`: same folder, logs appended."""
    run = tmp_path / "outputs" / "circles_infogail" / "seed0_first"
    cfg = compose_cfg("circles", runs["circles"].parent)
    first = run_training(cfg, run)  # 2 iterations, checkpoint at each
    reward_csv = run / "logs" / "scalars" / "reward.csv"
    assert _steps(reward_csv) == [1, 2]
    # a row logged after the last checkpoint (a killed run) is dropped on resume
    reward_csv.write_text(reward_csv.read_text() + "3,0.5\n")
    before = sorted(p.name for p in (tmp_path / "outputs" / "circles_infogail").iterdir())
    common = [
        "experiment=circles",
        f"data_root={runs['circles'].parent}",
        *TINY,
        "trainer.iterations=4",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    changed = subprocess.run(
        _train_cmd(*common, f"resume={run / 'checkpoint.pt'}", "trainer.critic_lr=0.5"),
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert changed.returncode != 0
    assert "trainer.critic_lr" in changed.stderr and "resume_allow_config_change" in changed.stderr
    done = subprocess.run(
        _train_cmd(*common, f"resume={run / 'checkpoint.pt'}"),
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    after = sorted(p.name for p in (tmp_path / "outputs" / "circles_infogail").iterdir())
    assert after == before == ["seed0_first"], "a resumed run must not open a new folder"
    resumed = json.loads((run / "metrics.json").read_text())
    assert resumed["iterations"] == 4
    # the run's wall time: the first start's (carried by its checkpoint) and the resumed one's
    carried = resumed["train_wall_time_carried_s"]
    assert 0 < carried <= first["train_wall_time_s"] + 0.01
    assert resumed["train_wall_time_s"] > carried
    assert _steps(reward_csv) == [1, 2, 3, 4]
    assert "iterations: 4" in (run / "config.yaml").read_text()


def test_a_fresh_run_in_a_used_folder_starts_its_logs_afresh(runs, tmp_path):
    """A start killed before its first checkpoint left rows: the next start must not append."""
    run = tmp_path / "killed_early"
    reward_csv = run / "logs" / "scalars" / "reward.csv"
    reward_csv.parent.mkdir(parents=True)
    reward_csv.write_text("1,0.25\n2,0.5\n3,0.75\n")
    run_training(compose_cfg("circles", runs["circles"].parent), run)
    assert _steps(reward_csv) == [1, 2]


def test_resume_refuses_a_changed_config_naming_the_fields(runs, tmp_path):
    checkpoint = runs["circles"] / "checkpoint.pt"
    root = runs["circles"].parent
    # the budget and bookkeeping may change; the checkpoint's folder may be given instead
    check_resume_config(compose_cfg("circles", root, "trainer.iterations=9"), checkpoint)
    check_resume_config(compose_cfg("circles", root, "logger.backend=none"), runs["circles"])
    changed = compose_cfg("circles", root, "trainer.lambda_info=0.5", "seed=3")
    with pytest.raises(ResumeConfigError, match=r"\['seed', 'trainer.lambda_info'\]") as err:
        check_resume_config(changed, checkpoint)
    assert "trainer.lambda_info: 0.3 -> 0.5" in str(err.value)
    with pytest.raises(ResumeConfigError, match="seed"):
        check_resume_config(
            compose_cfg(
                "circles", root, "trainer.lambda_info=0.5", "seed=3",
                "resume_allow_config_change=[trainer.lambda_info]",
            ),
            checkpoint,
        )  # fmt: skip
    check_resume_config(
        compose_cfg(
            "circles", root, "trainer.lambda_info=0.5", "seed=3",
            "resume_allow_config_change=[trainer,seed]",
        ),
        checkpoint,
    )  # fmt: skip
    check_resume_config(
        compose_cfg("circles", root, "seed=3", "resume_allow_config_change=true"), checkpoint
    )
    # without a config.yaml beside it, the checkpoint's own trainer config is the reference
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "ckpt_2.pt").write_bytes(checkpoint.read_bytes())  # any file name
    check_resume_config(compose_cfg("circles", root), alone / "ckpt_2.pt")
    with pytest.raises(ResumeConfigError, match="trainer.critic_lr"):
        check_resume_config(
            compose_cfg("circles", root, "trainer.critic_lr=0.5"), alone / "ckpt_2.pt"
        )


def test_config_differences_and_missing_checkpoint(tmp_path):
    diff = config_differences({"a": {"b": 1}, "c": 2}, {"a": {"b": 1}, "d": 3})
    assert diff == {"c": (2, "<missing>"), "d": ("<missing>", 3)}
    # an option added later with a null default matches its absence, not another value
    assert config_differences({"m": {"x": 1}}, {"m": {"x": 1, "new": None}}) == {}
    assert config_differences({"m": {"x": 1, "new": None}}, {"m": {"x": 1}}) == {}
    assert config_differences({"m": {"new": None}}, {"m": {"new": [0]}}) == {"m.new": (None, [0])}
    cmd = _train_cmd("experiment=circles", f"resume={tmp_path / 'nope' / 'checkpoint.pt'}")
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode != 0 and "no checkpoint" in done.stderr
    assert not (tmp_path / "nope").exists() and not (tmp_path / "outputs").exists()

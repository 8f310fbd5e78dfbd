"""infogail-reproduce end to end at the quick budget: runs, Table 1, figures, results.md, resume."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from omegaconf import OmegaConf

from infogail_trl.cli import reproduce
from infogail_trl.reproduce import training

TABLE1_ROWS = ("Chance", "K-means", "PCA", "InfoGAIL (Q)", "SVM", "CNN")


def _quick_reproduction(root, task: str):
    """``infogail-reproduce --profile quick --tasks <task> --seeds 0`` under ``root``."""
    out, data = root / "out", root / "data"
    argv = ["--profile", "quick", "--tasks", task, "--seeds", "0"]
    argv += ["--out", str(out), "--data-root", str(data)]
    assert reproduce.main(argv) == 0
    return out, data, argv


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """One quick reproduction of pass (seed 0: InfoGAIL, GAIL, BC), demos recorded on the way."""
    return _quick_reproduction(tmp_path_factory.mktemp("reproduce"), "pass")


@pytest.fixture
def no_training(monkeypatch):
    """Any training in the test is an error: what it runs must come from complete runs."""

    def refuse(*args, **kwargs):
        raise AssertionError("infogail-reproduce trained a run it should have skipped")

    monkeypatch.setattr(training, "run_training", refuse)


def _results(out):
    return (out / "results.md").read_text()


def test_runs_and_demos_are_written(reproduced):
    out, data, _ = reproduced
    assert sorted(p.name for p in (data / "data" / "demos").glob("*.mcap")) == [
        "pass_e3_h100_s0.mcap"
    ]
    for algo in reproduce.ALGOS:
        run = out / "runs" / f"pass_{algo}" / "seed0"
        metrics = json.loads((run / "metrics.json").read_text())
        assert metrics["algo"] == algo and metrics["seed"] == 0
        assert metrics["iterations"] == (0 if algo == "bc" else 2)
    # InfoGAIL was trained in stages (BC init, iteration 1, 2: the default 4 points of 2
    # iterations), each resuming the last, evaluated after each; its wall time is the run's
    # (each stage's checkpoint carries the time so far), the sum of the stages' own
    info = out / "runs" / "pass_infogail" / "seed0"
    metrics = json.loads((info / "metrics.json").read_text())
    assert metrics["progress_stages"] == [0, 1, 2]
    stages = [json.loads((info / "progress" / f"iter_{k}.json").read_text()) for k in (0, 1, 2)]
    assert [s["iterations"] for s in stages] == [0, 1, 2]
    assert [s["train_wall_time_carried_s"] > 0 for s in stages] == [False, True, True]
    assert metrics["train_wall_time_s"] == pytest.approx(stages[-1]["train_wall_time_s"], abs=0.02)
    assert metrics["train_wall_time_s"] == pytest.approx(
        sum(metrics["train_wall_time_stages_s"]), abs=0.02
    )
    assert min(metrics["train_wall_time_stages_s"]) > 0
    # reproduce.json: the calls' wall time (training and evaluations) holds the training time
    timing = json.loads((info / "reproduce.json").read_text())
    assert timing["train_s"] == pytest.approx(metrics["train_wall_time_s"], abs=0.02)
    assert timing["wall_s"] >= timing["train_s"] > 0
    assert (out / "table1" / "pass_seed0.json").is_file()


def test_results_md_holds_every_table_and_figure(reproduced):
    out, _, _ = reproduced
    text = _results(out)
    assert "profile `quick`" in text and "random(seed=0)" in text
    assert "infogail-reproduce --profile quick --tasks pass --seeds 0" in text
    # Table 1: every row, with a measured accuracy and the paper's number (pass)
    for label in TABLE1_ROWS:
        assert re.search(
            rf"^\| {re.escape(label)} \| [-\w]+ \| \d\.\d{{3}} \| \d\.\d{{3}} \| "
            r"\d\.\d{3} \|$",
            text,
            re.M,
        ), label
    # the behaviour table: one row per method, every column filled (BC has no posterior)
    for label in ("InfoGAIL", "GAIL", "BC"):
        row = re.search(rf"^\| {label} \| 1 \|(.*)\|$", text, re.M)
        assert row, label
        cells = [c.strip() for c in row.group(1).split("|")]
        assert len(cells) == len(reproduce.BEHAVIOUR_COLUMNS)
        assert all(re.fullmatch(r"\d+(\.\d+)?", c) for c in cells[1:]), cells
        assert (cells[0] == "n/a") == (label == "BC")
    assert "### Targets (issue 9, pass)" in text
    # every linked figure exists; the paper's figures are all among them
    links = re.findall(r"\]\(([^)]+\.png)\)", text)
    assert links and all((out / link).stat().st_size > 0 for link in links)
    for name in (
        "compare_seed0",
        "infogail_seed0_trajectories",
        "gail_seed0_trajectories",
        "bc_seed0_trajectories",
        "infogail_seed0_frames",
        "infogail_seed0_interpolated",
        "infogail_seed0_progress",
    ):
        assert f"figures/pass/{name}.png" in links, name
    # wall times: every run and the total
    wall = text.split("## Wall time", 1)[1]
    assert wall.count("| trained |") == 3 and "| **total** |" in wall


def test_a_second_invocation_trains_nothing(reproduced, no_training):
    out, _, argv = reproduced
    metrics = sorted(out.glob("runs/*/seed0/metrics.json"))
    before = {p: p.stat().st_mtime_ns for p in metrics}
    cache = out / "table1" / "pass_seed0.json"
    cache_before = cache.stat().st_mtime_ns

    assert reproduce.main(argv) == 0
    assert {p: p.stat().st_mtime_ns for p in metrics} == before
    assert cache.stat().st_mtime_ns == cache_before  # the baselines came from the cache
    text = _results(out)
    assert text.split("## Wall time", 1)[1].count("| skipped (complete) |") == 3
    for label in TABLE1_ROWS:
        assert f"| {label} |" in text


def test_dry_run_another_config_and_another_profile(reproduced, capsys):
    out, data, argv = reproduced
    results = (out / "results.md").stat().st_mtime_ns
    assert reproduce.main([*argv, "--dry-run"]) == 0
    printed = capsys.readouterr().out
    for algo in reproduce.ALGOS:
        assert f"pass_{algo} seed0: done" in printed
    assert "infogail-train experiment=pass_gail profile=quick seed=0" in printed
    # a run trained with another config is refused, naming the field
    assert reproduce.main([*argv, "--dry-run", "trainer.critic_lr=0.5"]) == 2
    assert "trainer.critic_lr: 5e-05 -> 0.5" in capsys.readouterr().err
    # another profile's results are never overwritten
    other = ["--profile", "cpu", "--tasks", "pass", "--out", str(out), "--data-root", str(data)]
    assert reproduce.main([*other, "--dry-run"]) == 2
    assert "holds the results of profile 'quick'" in capsys.readouterr().err
    assert (out / "results.md").stat().st_mtime_ns == results


def test_train_only_trains_the_chosen_algos_and_writes_no_results(reproduced, tmp_path, capsys):
    _, data, _ = reproduced
    out = tmp_path / "shared"
    argv = ["--profile", "quick", "--tasks", "pass", "--seeds", "1", "--out", str(out)]
    argv += ["--data-root", str(data)]
    # a subset of the algorithms cannot make the results, which compare all of them
    assert reproduce.main([*argv, "--algos", "bc"]) == 2
    assert "needs train_only" in capsys.readouterr().err
    assert reproduce.main([*argv, "--algos", "bc", "--train-only"]) == 0
    assert (out / "runs" / "pass_bc" / "seed1" / "metrics.json").is_file()
    assert not (out / "runs" / "pass_infogail").exists()
    assert not (out / "runs" / "pass_gail").exists()
    assert not (out / "results.md").exists()
    assert reproduce.main([*argv, "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "pass_bc seed1: done" in printed and "pass_gail seed1: train" in printed


def test_results_only_writes_the_complete_runs_and_lists_the_missing(
    reproduced, tmp_path, no_training
):
    import shutil

    out, data, _ = reproduced
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    (copy / "runs" / "pass_gail" / "seed0" / "metrics.json").unlink()  # GAIL seed 0 unfinished

    argv = ["--profile", "quick", "--tasks", "pass", "--seeds", "0", "7", "--out", str(copy)]
    assert reproduce.main([*argv, "--data-root", str(data), "--results-only"]) == 0
    text = (copy / "results.md").read_text()
    assert "--results-only" in text and f"--out {copy} " in text  # the command that made it
    missing = text.split("planned runs are not trained yet", 1)
    assert missing[0].rstrip().endswith("4") and "pass_gail seed0" in missing[1].split("\n", 1)[0]
    for algo in reproduce.ALGOS:
        assert f"pass_{algo} seed7" in text
        assert not (copy / "runs" / f"pass_{algo}" / "seed7").exists()
    assert "| InfoGAIL (Q) |" in text  # seed 0's Table 1 is there
    trajectories = text.split("Trajectories by code", 1)[1].split("\n\n", 2)[1]
    assert "| GAIL | not trained yet |" in trajectories and "seed 7" not in trajectories
    assert "vs BC, GAIL, InfoGAIL, seed 0" not in text  # no comparison without GAIL
    # nothing complete: an error, not an empty page
    empty = ["--profile", "quick", "--tasks", "turn", "--seeds", "0", "--out", str(copy)]
    assert reproduce.main([*empty, "--data-root", str(data), "--results-only"]) == 2


def test_the_page_command_keeps_the_progress_points_its_runs_were_staged_with(
    reproduced, tmp_path, no_training
):
    """A run counts as done only with the stages it was planned with, so a page written with
    other ``--progress-points`` must say so, or its own command would not find the runs."""
    import shutil

    out, data, _ = reproduced
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    argv = ["--profile", "quick", "--tasks", "pass", "--seeds", "0", "--out", str(copy)]
    argv += ["--data-root", str(data), "--results-only"]
    # 2 iterations at 3 points are the stages of 4 points: [0, 1, 2]; the runs are complete
    assert reproduce.main([*argv, "--progress-points", "3"]) == 0
    text = (copy / "results.md").read_text()
    assert f"--out {copy} --progress-points 3 --results-only" in text
    assert "planned runs are not trained yet" not in text
    # at the default the option is left out of the command
    assert reproduce.main(argv) == 0
    assert f"--out {copy} --results-only" in (copy / "results.md").read_text()


@pytest.fixture(scope="module")
def reproduced_traffic(tmp_path_factory):
    """One quick reproduction of traffic's Table 2 (seed 0: every row), demos recorded."""
    return _quick_reproduction(tmp_path_factory.mktemp("reproduce_traffic"), "traffic")


def test_traffic_trains_every_row_of_table2_on_heldout_scenarios(reproduced_traffic):
    out, data, _ = reproduced_traffic
    assert [p.name for p in (data / "data" / "demos").glob("*.mcap")] == ["traffic_e3_h20_s0.mcap"]
    configs = {}
    for row in reproduce.TABLE2_ROWS:
        run = out / "runs" / f"traffic_{row}" / "seed0"
        metrics = json.loads((run / "metrics.json").read_text())
        assert metrics["iterations"] == (0 if row == "bc" else 2) and metrics["num_codes"] == 1
        # one code, nothing to select: no posterior accuracy, modes or consistency to report
        assert metrics["posterior_accuracy"] is None and metrics["code_consistency"] is None
        assert metrics["modes_reproduced"] is None
        # evaluated on held-out scenarios: 2 episodes, env seeds 1000000 + i
        assert metrics["eval_seed"] == 1_000_000 and len(metrics["distances"]) == 2
        assert metrics["mean_distance"] == pytest.approx(np.mean(metrics["distances"]), abs=0.01)
        # and once more with the policy's mean action, on the same scenarios
        mean_action = metrics["mean_action"]
        assert mean_action["deterministic"] is True and metrics["deterministic"] is False
        assert mean_action["eval_seed"] == 1_000_000 and len(mean_action["distances"]) == 2
        configs[row] = OmegaConf.load(run / "config.yaml")
        if row != "bc":  # the learning curve: one distance per iteration
            curve = run / "logs" / "scalars" / "rollout" / "mean_distance.csv"
            assert [int(line.split(",")[0]) for line in curve.read_text().split()] == [1, 2]
    # each ablation is the full preset with its one technique removed
    full = configs["infogail"].trainer
    assert (full.critic_loss, full.lambda_env, full.replay_buffer) == ("wgan", 1.0, True)
    assert configs["no_wgan"].trainer.critic_loss == "gan"
    assert configs["no_ra"].trainer.lambda_env == 0.0
    assert configs["no_rb"].trainer.replay_buffer is False
    gail = configs["gail"].trainer
    assert (gail.critic_loss, gail.lambda_env, gail.replay_buffer) == ("gan", 0.0, False)
    for row, cfg in configs.items():
        assert cfg.latent.dim == 1 and cfg.trainer.lambda_info == 0.0, row
        assert cfg.env.horizon == 20 and cfg.trainer.posterior_steps == 0, row  # quick_traffic


def test_traffic_results_hold_table2_the_expert_targets_and_curves(reproduced_traffic):
    out, _, _ = reproduced_traffic
    text = _results(out)
    assert "## traffic: Table 2" in text and "`infogail-reproduce --profile quick" in text
    paper = {"Behavior Cloning": "701.83", "GAIL": "914.45", "InfoGAIL \\ RB": "1031.13"}
    paper.update({"InfoGAIL \\ RA": "1123.89", "InfoGAIL \\ WGAN": "1177.72"})
    paper.update(
        {"InfoGAIL (all techniques)": "1226.68", "Expert (scripted; paper: human)": "1203.51"}
    )
    for label, number in paper.items():
        row = re.search(rf"\| {re.escape(label)} \| ([0-9.]+)[^|]*\|.*\| {number} \|", text)
        assert row and float(row.group(1)) > 10, label  # 20 steps at ~25 m/s: ~50 m
    # the expert drove the same held-out scenarios (cached), and never crashed there
    expert = json.loads((out / "table2" / "expert_seed0.json").read_text())
    assert expert["key"]["env_seeds"] == [1_000_000, 1_000_001]
    assert expert["metrics"]["crash_rate"] == 0.0 and len(expert["metrics"]["distances"]) == 2
    targets = text.split("### Targets (issue 10", 1)[1].split("###", 1)[0]
    for target in ("GAIL beyond BC", "every InfoGAIL variant beyond GAIL", "within 10 %"):
        assert target in targets
    assert re.search(
        r"\| InfoGAIL at least as far as InfoGAIL \\ RB \| [0-9.]+ vs [0-9.]+ \|", text
    )
    mean_action = text.split("### Table 2 with the policies' mean action", 1)[1]
    mean_action = mean_action.split("### Per run", 1)[0]
    for label, number in paper.items():
        assert re.search(rf"\| {re.escape(label)} \| [0-9.]+[^|]*\|.*\| {number} \|", mean_action)
    assert "| InfoGAIL within 10 % of the expert's distance |" in mean_action
    assert "mean action: distance" in text.split("### Per run", 1)[1]
    assert (out / "figures" / "traffic" / "learning_curves.png").stat().st_size > 5000
    assert "![traffic learning curves](figures/traffic/learning_curves.png)" in text


def test_traffic_rows_are_validated_and_resume_trains_nothing(reproduced_traffic, no_training):
    out, _, argv = reproduced_traffic
    cache = out / "table2" / "expert_seed0.json"
    before = cache.stat().st_mtime_ns

    assert reproduce.main(argv) == 0
    assert cache.stat().st_mtime_ns == before  # the expert row came from its cache
    assert reproduce.experiment_name("traffic", "no_rb") == "traffic_no_rb"
    with pytest.raises(ValueError, match="pass has no row 'no_rb'"):
        reproduce.experiment_name("pass", "no_rb")
    # a subset of Table 2's rows needs --train-only, naming the rows left out
    with pytest.raises(ValueError, match=r"traffic: \['no_wgan', 'no_ra', 'no_rb', 'gail', 'bc'\]"):
        reproduce.reproduce(profile="quick", tasks=["traffic"], out=out, algos=["infogail"])


def test_a_copy_without_checkpoints_reuses_table1_from_its_cache(reproduced, tmp_path, monkeypatch):
    """A fresh checkout: the run folders' small files and Table 1's cache are committed, the
    checkpoints are not, and every path and modification time differs."""
    import shutil

    import infogail_trl.evaluation as evaluation

    out, data, _ = reproduced
    copy, demos = tmp_path / "checkout", tmp_path / "data"
    shutil.copytree(out, copy)
    shutil.copytree(data, demos)  # the same demos, re-recorded elsewhere: same content
    for pt in copy.glob("runs/**/*.pt"):  # .gitignore: no .pt file of a run folder is committed
        pt.unlink()

    def no_fit(*args, **kwargs):
        raise AssertionError("Table 1 was refitted although its cache matches")

    monkeypatch.setattr(evaluation, "mode_classifier_table", no_fit)
    monkeypatch.setattr(training, "run_training", no_fit)
    argv = ["--profile", "quick", "--tasks", "pass", "--seeds", "0", "--out", str(copy)]
    assert reproduce.main([*argv, "--data-root", str(demos), "--results-only"]) == 0

    def table1_rows(path):
        section = path.read_text().split("### Table 1", 1)[1].split("###", 1)[0]
        return [line for line in section.splitlines() if line.startswith("|")]

    # the same Table 1, Q row included
    assert table1_rows(copy / "results.md") == table1_rows(out / "results.md")
    assert any(row.startswith("| InfoGAIL (Q) |") for row in table1_rows(copy / "results.md"))
    # a cache that does not match (other demos) cannot stand in for a missing checkpoint
    cache = copy / "table1" / "pass_seed0.json"
    stale = json.loads(cache.read_text())
    stale["infogail"]["key"]["seed"] = 5
    cache.write_text(json.dumps(stale))
    with pytest.raises(reproduce.ReproduceError, match="checkpoint.pt is absent"):
        reproduce.reproduce(
            profile="quick",
            tasks=["pass"],
            seeds=[0],
            out=copy,
            data_root=demos,
            results_only=True,
        )


def test_the_settings_table_has_one_column_per_task():
    """results.md's settings: each task's own (cpu: pass 60 iterations, turn 120, traffic 40)."""
    configs = {
        task: reproduce.compose_run_config(task, "infogail", profile="cpu", seed=0, data_root=".")
        for task in ("pass", "turn", "traffic")
    }
    table = reproduce.settings_markdown(configs).splitlines()
    assert table[0] == "| setting | pass | turn | traffic |"
    assert "| iterations (InfoGAIL, GAIL) | 60 | 120 | 40 |" in table
    assert "| envs per iteration | 10 | 10 | 4 |" in table
    assert all(row.count("|") == 5 for row in table)


@pytest.mark.parametrize(
    ("out", "points", "results_only"),
    [("docs/results/cpu", 4, False), ("docs/results/cpu", 4, True), ("o", 6, False)],
)
def test_the_page_command_parses_back_to_the_same_plan(out, points, results_only):
    """The command a results page states is the one that made it: it parses, overrides
    included, whatever option comes last before them (a list of seeds, a flag)."""
    import shlex
    from pathlib import Path

    overrides = ["threads=1", "+env.expert_noise.sigma=[0.30,0.08]"]
    command = reproduce._command(
        "cpu", ["pass", "traffic"], [0, 1, 2], overrides, out=Path(out), points=points,
        results_only=results_only,
    )  # fmt: skip
    args = reproduce._parser().parse_args(shlex.split(command)[1:])
    assert (args.profile, args.tasks, args.seeds) == ("cpu", ["pass", "traffic"], [0, 1, 2])
    assert args.overrides == overrides and args.results_only is results_only
    assert args.progress_points == points and (args.out or "docs/results/cpu") == out

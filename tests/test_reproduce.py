"""infogail-reproduce end to end at the quick budget: runs, Table 1, figures, results.md, resume."""

from __future__ import annotations

import json
import re

import pytest

from infogail_trl.cli import reproduce

TABLE1_ROWS = ("Chance", "K-means", "PCA", "InfoGAIL (Q)", "SVM", "CNN")


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """One quick reproduction of pass (seed 0: InfoGAIL, GAIL, BC), demos recorded on the way."""
    root = tmp_path_factory.mktemp("reproduce")
    out, data = root / "out", root / "data"
    argv = ["--profile", "quick", "--tasks", "pass", "--seeds", "0"]
    argv += ["--out", str(out), "--data-root", str(data)]
    assert reproduce.main(argv) == 0
    return out, data, argv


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
    # iterations), each resuming the last, evaluated after each; its wall time sums the stages'
    info = out / "runs" / "pass_infogail" / "seed0"
    metrics = json.loads((info / "metrics.json").read_text())
    assert metrics["progress_stages"] == [0, 1, 2]
    stages = [json.loads((info / "progress" / f"iter_{k}.json").read_text()) for k in (0, 1, 2)]
    assert [s["iterations"] for s in stages] == [0, 1, 2]
    assert metrics["train_wall_time_s"] == pytest.approx(
        sum(s["train_wall_time_s"] for s in stages), abs=0.02
    )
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


def test_a_second_invocation_trains_nothing(reproduced, monkeypatch):
    out, _, argv = reproduced
    metrics = sorted(out.glob("runs/*/seed0/metrics.json"))
    before = {p: p.stat().st_mtime_ns for p in metrics}
    cache = out / "table1" / "pass_seed0.json"
    cache_before = cache.stat().st_mtime_ns

    def no_training(*args, **kwargs):
        raise AssertionError("infogail-reproduce retrained a complete run")

    monkeypatch.setattr(reproduce, "run_training", no_training)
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
    reproduced, tmp_path, monkeypatch
):
    import shutil

    out, data, _ = reproduced
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    (copy / "runs" / "pass_gail" / "seed0" / "metrics.json").unlink()  # GAIL seed 0 unfinished

    def no_training(*args, **kwargs):
        raise AssertionError("--results-only trained a run")

    monkeypatch.setattr(reproduce, "run_training", no_training)
    argv = ["--profile", "quick", "--tasks", "pass", "--seeds", "0", "7", "--out", str(copy)]
    assert reproduce.main([*argv, "--data-root", str(data), "--results-only"]) == 0
    text = (copy / "results.md").read_text()
    assert "--results-only" in text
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

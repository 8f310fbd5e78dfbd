"""The sections of ``results.md``, one per task: Table 1 and the behaviour of the codes
(pass, turn: :func:`_task_section`), or Table 2 (traffic: :func:`_table2_section`)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from infogail_trl.reproduce.figures import interpolated_figure, is_stale, progress_figure
from infogail_trl.reproduce.log import log_progress
from infogail_trl.reproduce.plan import ALGOS, TASK_PLANS, PlannedRun
from infogail_trl.reproduce.tables import (
    LABELS,
    behaviour_markdown,
    expert_row,
    per_code_markdown,
    progress_markdown,
    table1,
    table2_settings,
    targets_markdown,
)


def _link(path: Path, root: Path) -> str:
    return path.resolve().relative_to(root.resolve()).as_posix()


def _task_section(
    task: str,
    runs: Sequence[PlannedRun],
    *,
    out: Path,
    command: str,
    options: Mapping[str, Any],
    force: bool,
) -> list[str]:
    figures = out / "figures" / task
    figures.mkdir(parents=True, exist_ok=True)
    seeds = sorted({r.seed for r in runs})
    by_algo = {a: [r.metrics or {} for r in runs if r.algo == a] for a in TASK_PLANS[task].rows}
    tables = table1(runs, cache_dir=out / "table1", options=options, force=force)
    log_progress(f"{task}: Table 1 done; figures")
    first = runs[0].config
    lines = [f"## {task}", ""]

    lines += [f"### Table 1 ({task}): the mode of single (frame, aux, action) pairs", ""]
    lines += [f"`{command}`", ""]
    if not tables:
        lines += ["No complete InfoGAIL run of this task yet: Table 1 is not written.", ""]
    else:
        lines += _table1_lines(task, tables, first, options)
    lines += _behaviour_lines(task, runs, by_algo, first, command, out, tables)
    lines += _figure_lines(task, runs, seeds, figures, out, force=force)
    return lines


def _table1_lines(
    task: str, tables: Sequence[Mapping[str, Any]], first: DictConfig, options: Mapping[str, Any]
) -> list[str]:
    from infogail_trl.evaluation import mode_classifier_markdown

    lines = [mode_classifier_markdown(tables, paper=task == "pass"), ""]
    t0 = tables[0]
    lines += [
        f"Accuracy on the held-out demonstrations ({t0['episodes']['heldout']} episodes, "
        f"{t0['steps']['heldout']} pairs; train split {t0['episodes']['train']} episodes, "
        f"{t0['steps']['train']} pairs): the split the training uses (env.demos.heldout_share "
        f"{first.env.demos.heldout_share}, split_seed {first.env.demos.split_seed}), the same for "
        "every seed. Column `seed s`: the baselines fitted with seed s (their random "
        "initialisations and the CNN's batch order) and the posterior Q of InfoGAIL run seed "
        "s. Every method is fitted and matched (codes to modes) on the train split and scored "
        "on the held-out one (`mode_classifier_table`). Inputs: "
        f"`{t0['inputs']['frame']}` + {', '.join(t0['inputs']['vectors'])}.",
        "",
    ]
    if options:
        lines += [
            f"Fits at this profile's budget (TABLE1_OPTIONS): `{json.dumps(dict(options))}`.",
            "",
        ]
    return lines


def _behaviour_lines(
    task: str,
    runs: Sequence[PlannedRun],
    by_algo: Mapping[str, list],
    first: DictConfig,
    command: str,
    out: Path,
    tables: Sequence[Mapping[str, Any]],
) -> list[str]:
    from infogail_trl.cli.evaluate import metrics_table

    named = next((m for ms in by_algo.values() for m in ms if m.get("mode_names")), {})
    mode_names = named.get("mode_names", [])
    lines: list[str] = []
    lines += [f"### Behaviour of the codes ({task}; modes: {', '.join(mode_names)})", ""]
    lines += [f"`{command}`", "", behaviour_markdown(by_algo), ""]
    lines += [
        f"Per code, {first.eval.episodes_per_code} rollouts of {first.env.horizon} steps with the "
        "code held fixed and actions sampled; a rollout follows a mode or none (crashed, off "
        "road, or neither). Posterior accuracy here is that of metrics.json (codes matched on the "
        "held-out pairs themselves); Table 1 matches on the train split. GAIL's Q is a probe "
        "(not in its reward); BC has none. Mean ± sample sd over the seeds.",
        "",
    ]
    run_dirs = [r.run_dir for r in runs]
    lines += ["### Per run", ""]
    lines += [
        "`infogail-eval --table " + " ".join(_link(d, out) for d in run_dirs) + f"` (in {out})",
        "",
        metrics_table(run_dirs),
        "",
        per_code_markdown(runs),
        "",
    ]
    lines += [f"### Targets (issue 9, {task})", "", targets_markdown(tables, by_algo), ""]
    return lines


def _figure_lines(
    task: str,
    runs: Sequence[PlannedRun],
    seeds: Sequence[int],
    figures: Path,
    out: Path,
    *,
    force: bool,
) -> list[str]:
    from infogail_trl.cli.evaluate import compare_runs

    lines = [f"### Figures ({task})", ""]
    for seed in seeds:
        trio = {r.algo: r for r in runs if r.seed == seed}
        if set(trio) != set(ALGOS):
            continue  # a seed whose three runs are not all complete: no comparison yet
        path = figures / f"compare_seed{seed}.png"
        dirs = [trio[a].run_dir for a in ("bc", "gail", "infogail")]
        sources = [d / "eval_trajectories.pt" for d in dirs]
        if not all(source.is_file() for source in sources) and not path.is_file():
            continue  # a checkout without the rollouts, and no committed figure
        if is_stale(path, sources, force=force):
            compare_runs(dirs, path)
        compare = "infogail-eval --compare " + " ".join(
            _link(trio[a].run_dir, out) for a in ("bc", "gail", "infogail")
        )
        lines += [
            f"**Expert (held-out demonstrations, by mode) vs BC, GAIL, InfoGAIL, seed {seed}** "
            f"(`{compare} --out {_link(path, out)}`):",
            "",
            f"![{task} compare seed {seed}]({_link(path, out)})",
            "",
        ]
    lines += [
        "**Trajectories by code and frame strips, every run** (the run's `figures/`, drawn by "
        "its evaluation):",
        "",
        "| run | " + " | ".join(f"seed {s}" for s in seeds) + " |",
        "|" + "---|" * (len(seeds) + 1),
    ]
    for algo in ALGOS:
        cells = []
        for seed in seeds:
            run = next((r for r in runs if r.algo == algo and r.seed == seed), None)
            if run is None:
                cells.append("not trained yet")
                continue
            links = []
            for name in ("trajectories", "frames"):
                src = run.run_dir / "figures" / f"{name}.png"
                if src.is_file():
                    dst = figures / f"{algo}_seed{run.seed}_{name}.png"
                    shutil.copyfile(src, dst)
                    links.append(f"[{name}]({_link(dst, out)})")
            cells.append(", ".join(links) or "-")
        lines.append(f"| {LABELS[algo]} | " + " | ".join(cells) + " |")
    lines.append("")
    for run in (r for r in runs if r.algo == "infogail"):
        frames = figures / f"infogail_seed{run.seed}_frames.png"
        if frames.is_file():
            lines += [
                f"**InfoGAIL seed {run.seed}: frames per code** (6 frames of the first rollout of "
                "each code, left to right in time):",
                "",
                f"![{task} frames seed {run.seed}]({_link(frames, out)})",
                "",
            ]
        path = interpolated_figure(
            run, figures / f"infogail_seed{run.seed}_interpolated.png", force=force
        )
        if path is not None:
            lines += [
                f"**InfoGAIL seed {run.seed}: the codes one-hot and interpolated [0.5, 0.5]** "
                f"({run.config.eval.episodes_per_code} sampled rollouts per code):",
                "",
                f"![{task} interpolated seed {run.seed}]({_link(path, out)})",
                "",
            ]
        path = progress_figure(run, figures / f"infogail_seed{run.seed}_progress.png", force=force)
        if path is None:
            lines += [
                f"Training progress of InfoGAIL seed {run.seed}: not drawn, the run was "
                "evaluated at its end only (--progress-points 1).",
                "",
            ]
        else:
            lines += [
                f"**InfoGAIL seed {run.seed}: training progress** (evaluated after iterations "
                f"{', '.join(str(k) for k in run.stages)}; each stage resumes the previous "
                "checkpoint):",
                "",
                f"![{task} progress seed {run.seed}]({_link(path, out)})",
                "",
                progress_markdown(run),
                "",
            ]
    return lines


def _table2_section(
    task: str,
    runs: Sequence[PlannedRun],
    *,
    out: Path,
    command: str,
    options: Mapping[str, Any],
    force: bool,
) -> list[str]:
    """Table 2 of ``task`` (traffic): distances per row, the expert, targets, curves."""
    from infogail_trl.evaluation import (
        learning_curves_figure,
        read_scalar_curve,
        table2_markdown,
        table2_rows,
    )

    plan = TASK_PLANS[task]
    by_row = {row: [r.metrics or {} for r in runs if r.algo == row] for row in plan.rows}
    expert = expert_row(runs, cache_dir=out / "table2", force=force)
    rows = table2_rows({**by_row, "expert": expert})
    first = runs[0].config
    lines = [f"## {task}: Table 2, distance driven before a crash (no latent code)", ""]
    lines += [f"`{command}`", "", table2_markdown(rows), ""]
    lines += [
        f"Distance: x travelled [m] in the first episode of each evaluation rollout, until a "
        f"crash or leaving the road, within {first.env.horizon} steps at 10 Hz; actions sampled; "
        "held-out scenarios (env seeds never used by training). Mean ± sample sd over seeds "
        "of each run's mean; median and std over every episode of the row. The expert: the "
        "scripted driver that recorded the demonstrations, on the same scenarios "
        "(`expert_rollouts`, cached in table2/). The paper's numbers are TORCS rollouts in "
        "its own (unstated) units: compare orderings, not values.",
        "",
        "Settings (each row is `configs/experiment/traffic[_<row>].yaml`, one change each from "
        "`traffic`):",
        "",
        table2_settings(first),
        "",
    ]
    lines += ["### Targets (issue 10: the paper's ordering)", "", *_targets_lines(rows), ""]
    # every run also driven with its mean action (eval.mean_action_rollouts): a second table
    with_mean_action = bool(runs) and all("mean_action" in (r.metrics or {}) for r in runs)
    if with_mean_action:
        by_row_mean_action = {row: [m["mean_action"] for m in ms] for row, ms in by_row.items()}
        rows_mean_action = table2_rows({**by_row_mean_action, "expert": expert})
        lines += [
            "### Table 2 with the policies' mean action",
            "",
            "The same runs and held-out scenarios, each policy driving its mean action instead "
            "of a sample (`eval.mean_action_rollouts`: `metrics.json`'s `mean_action`); the "
            "expert as above, with its own driving noise. The table above, with sampled "
            "actions, is the one the targets are set on.",
            "",
            table2_markdown(rows_mean_action),
            "",
            "Targets on these numbers:",
            "",
            *_targets_lines(rows_mean_action),
            "",
        ]
    extra = " mean action: distance | mean action: crash rate |" if with_mean_action else ""
    lines += ["### Per run", ""]
    lines += [
        "| row | seed | mean distance | median | std | crash rate | train wall time [s] |" + extra,
        "|---|---|---|---|---|---|---|" + "---|---|" * with_mean_action,
    ]
    for run in runs:
        m = run.metrics or {}
        cells = ""
        if with_mean_action:
            a = m["mean_action"]
            cells = f" {a['mean_distance']:.1f} | {a['crash_rate']:.2f} |"
        lines.append(
            f"| {LABELS[run.algo]} | {run.seed} | {m.get('mean_distance', 0.0):.1f} | "
            f"{m.get('median_distance', 0.0):.1f} | {m.get('std_distance', 0.0):.1f} | "
            f"{m.get('crash_rate', 0.0):.2f} | {m.get('train_wall_time_s', 0.0):.0f} |" + cells
        )
    curves = {}
    for row in plan.rows:
        seeds = [r for r in runs if r.algo == row and r.adversarial]
        found = [
            read_scalar_curve(r.run_dir)
            for r in seeds
            if (r.run_dir / "logs" / "scalars" / "rollout" / "mean_distance.csv").is_file()
        ]
        if found:
            curves[row] = found
    levels = {k: rows[k]["mean"] for k in ("bc", "expert") if k in rows}
    lines += [""]
    if curves:
        figure = learning_curves_figure(
            curves,
            levels=levels,
            out=out / "figures" / task / "learning_curves.png",
            title=f"{task}: distance per iteration (training batches, mean over seeds)",
        )
        lines += [
            "### Learning curves",
            "",
            "Distance per iteration: the first episode of each env of the iteration's training "
            "batch (`rollout/mean_distance` in the run's logs; training scenarios, sampled "
            "actions), mean over seeds, the seeds' range shaded; BC and the expert (evaluation "
            "means) as lines.",
            "",
            f"![{task} learning curves]({_link(figure, out)})",
            "",
        ]
    return lines


def _targets_lines(rows: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Table 2's targets (:func:`~infogail_trl.evaluation.table2_targets`) as markdown rows."""
    from infogail_trl.evaluation import table2_targets

    return [
        "| target | measured | met |",
        "|---|---|---|",
        *(f"| {t} | {m} | {'yes' if ok else 'no'} |" for t, m, ok in table2_targets(rows)),
    ]


SECTIONS = {"table1": _task_section, "table2": _table2_section}

"""``infogail-reproduce``: the visual results (pass, turn, traffic) made by one command.

    infogail-reproduce --profile cpu                    # docs/results/cpu/results.md
    infogail-reproduce --profile quick --tasks pass --seeds 0 --out /tmp/quick
    infogail-reproduce --profile cpu --dry-run          # what would be trained, what is done
    infogail-reproduce --profile cpu --seeds 1 --algos gail bc --train-only  # these runs only
    infogail-reproduce --profile cpu --train-only &  # twice: two processes share the runs
    infogail-reproduce --profile cpu --results-only     # results.md of the runs done so far
    infogail-reproduce --profile faithful device=cuda   # hydra overrides for every run

For each task, algorithm (InfoGAIL, GAIL, BC) and seed, a run folder
``OUT/runs/<task>_<algo>/seed<N>`` is written by :func:`~infogail_trl.cli.train.run_training`
with the config ``experiment=<task>[_<algo>] profile=<profile> seed=<N>`` (what
``infogail-train`` composes; the demonstrations are recorded under ``--data-root`` on first
use); ``OUT`` is ``--out``, by default ``docs/results/<profile>``. A run whose
``metrics.json`` is complete is skipped (``--force`` retrains it), one with a ``checkpoint.pt``
and no complete metrics continues from it, and an existing run trained with another config is
an error naming the fields: the command is resumable across sessions. The process training a
run holds its folder's ``training.lock``: two identical commands share the runs out (with
``--train-only`` each passes over what the other holds; without, the runs held elsewhere are
waited for before the results are written).

InfoGAIL runs train in stages (``--progress-points``): BC initialisation, evenly spaced
iterations, the end, each stage a resume of the previous checkpoint, evaluated after it
(``progress/iter_<k>.pt``, ``.json`` in the run folder): the training-progress figure (the
paper's Figures 3-4) and table. Then ``OUT/results.md`` holds, per task, Table 1
(:func:`~infogail_trl.evaluation.mode_classifier_table` on the task's held-out split; the
baselines are cached in ``OUT/table1/``), the behaviour of the codes (InfoGAIL vs GAIL vs BC,
mean ± sd over seeds), the per-run metrics, the targets of issue 9, the figures (copied under
``OUT/figures/``) and the wall times, each with the command that made it.

Traffic is the paper's Table 2 instead (:data:`TABLE2_ROWS`: InfoGAIL with every technique,
its three ablations, GAIL, BC; no latent code): one run per row and seed, each evaluated at its
end on held-out scenarios (``eval.seed_offset``), the distance driven before a crash per row
(mean ± sd over seeds, pooled median and std), the scripted expert on the same scenarios
(cached in ``OUT/table2/``), the paper's ordering checked, and the distance per iteration of
every row (the training batches' ``rollout/mean_distance``) in one figure.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig

from infogail_trl._atomic import atomic_write_text
from infogail_trl._threads import torch_threads
from infogail_trl.reproduce.log import START, log_progress
from infogail_trl.reproduce.page import SECTIONS
from infogail_trl.reproduce.plan import (
    ALGOS,
    DEFAULT_PROGRESS_POINTS,
    PROFILES,
    ROWS,
    TABLE2_ROWS,
    TASK_PLANS,
    TASKS,
    PlannedRun,
    ReproduceError,
    TaskPlan,
    compose_run_config,
    experiment_name,
    plan_runs,
    progress_points,
    read_json,
    write_json,
)
from infogail_trl.reproduce.tables import (
    BEHAVIOUR_COLUMNS,
    TABLE1_OPTIONS,
    behaviour_markdown,
    mean_sd,
    settings_markdown,
    table1,
    wall_markdown,
)
from infogail_trl.reproduce.training import MANIFEST, RunHeldElsewhere, ensure_run, train_runs

__all__ = [
    "ALGOS",
    "BEHAVIOUR_COLUMNS",
    "PROFILES",
    "TABLE1_OPTIONS",
    "TABLE2_ROWS",
    "TASKS",
    "TASK_PLANS",
    "TaskPlan",
    "PlannedRun",
    "ReproduceError",
    "RunHeldElsewhere",
    "behaviour_markdown",
    "compose_run_config",
    "ensure_run",
    "experiment_name",
    "main",
    "mean_sd",
    "plan_runs",
    "progress_points",
    "reproduce",
    "table1",
    "train_runs",
]


def _command(
    profile: str,
    tasks: Sequence[str],
    seeds: Sequence[int],
    overrides: Sequence[str],
    *,
    out: Path,
    points: int = DEFAULT_PROGRESS_POINTS,
    results_only: bool = False,
) -> str:
    """The command that rewrites the page: the options that changed the plan, then the
    overrides (after ``--`` where they would otherwise be read as more ``--seeds``).

    Example:
        >>> _command("cpu", ["turn"], [0], ["seed=1"], out=Path("o"), points=6)
        'infogail-reproduce --profile cpu --tasks turn --seeds 0 --out o --progress-points 6 seed=1'
        >>> _command("cpu", ["turn"], [0, 1], ["threads=1"], out=Path("docs/results/cpu"))
        'infogail-reproduce --profile cpu --tasks turn --seeds 0 1 -- threads=1'
    """
    words = ["infogail-reproduce", "--profile", profile, "--tasks", *tasks, "--seeds"]
    words += [str(s) for s in seeds]
    after_seeds = len(words)
    if out != Path("docs") / "results" / profile:
        words += ["--out", shlex.quote(str(out))]
    if int(points) != DEFAULT_PROGRESS_POINTS:  # the stages a run must have to count as done
        words += ["--progress-points", str(int(points))]
    if results_only:
        words.append("--results-only")
    if overrides and len(words) == after_seeds:
        words.append("--")
    return " ".join([*words, *(shlex.quote(o) for o in overrides)])


# ------------------------------------------------------------------------------ entry
def reproduce(
    *,
    profile: str,
    tasks: Sequence[str] = TASKS,
    seeds: Sequence[int] = (0, 1, 2),
    out: str | os.PathLike | None = None,
    data_root: str | os.PathLike | None = None,
    force: bool = False,
    dry_run: bool = False,
    overrides: Sequence[str] = (),
    points: int = DEFAULT_PROGRESS_POINTS,
    algos: Sequence[str] | None = None,
    train_only: bool = False,
    results_only: bool = False,
) -> Path | None:
    """Train what is missing, then write ``out/results.md``; returns its path (``dry_run``:
    prints the plan, writes nothing, returns ``None``).

    ``train_only`` trains the planned runs (of ``algos`` only, if given) and stops there,
    returning ``None``: to share the training among processes, which pass over the runs
    another one is training (:func:`train_runs`; machines that share no file locks give each
    its own ``--algos`` or ``--seeds``); a later call without it writes ``results.md``, and
    one that finds runs held waits for them.
    ``results_only`` trains nothing: ``results.md`` is written from the planned runs that are
    complete, and lists the others as not trained yet (a reproduction in progress).

    ``out`` defaults to ``docs/results/<profile>`` (so one profile never overwrites another's
    results; a folder holding another profile's results is refused unless ``force``),
    ``data_root`` (where the demonstrations are, recorded on first use) to the current
    directory.
    """
    t_start = START[0] = time.perf_counter()
    out = Path(out) if out is not None else Path("docs") / "results" / profile
    data_root = Path(data_root) if data_root is not None else Path.cwd()
    unknown = [t for t in tasks if t not in TASKS]
    if unknown or not tasks or not seeds:
        raise ValueError(
            f"infogail-reproduce: tasks must be among {TASKS} and seeds given, got tasks "
            f"{list(tasks)}, seeds {list(seeds)}"
        )
    if algos is not None and (not algos or any(a not in ROWS for a in algos)):
        raise ValueError(f"infogail-reproduce: algos must be among {ROWS}, got {list(algos)}")
    if train_only and results_only:
        raise ValueError("infogail-reproduce: train_only and results_only exclude each other")
    if algos is not None and not train_only:
        left_out = {t: [r for r in TASK_PLANS[t].rows if r not in algos] for t in tasks}
        if any(left_out.values()):
            raise ValueError(
                f"infogail-reproduce: algos {list(algos)} needs train_only (--train-only): the "
                "results compare every row of a task, and these are left out: "
                + "; ".join(f"{t}: {rows}" for t, rows in left_out.items() if rows)
            )
    runs = plan_runs(
        profile=profile,
        tasks=tasks,
        seeds=seeds,
        out=out,
        data_root=data_root,
        overrides=overrides,
        points=points,
        algos=algos,
    )
    manifest = read_json(out / MANIFEST)
    if manifest is not None and manifest.get("profile") != profile and not force:
        raise ReproduceError(
            f"{out} holds the results of profile {manifest.get('profile')!r}, not {profile!r}; "
            "write to another --out (or --force to retrain there)"
        )
    if dry_run:
        for run in runs:
            run.check_config()
            stages = f" (evaluated after iterations {run.stages})" if len(run.stages) > 1 else ""
            print(f"{run.name}: {'train' if force else run.status()}{stages} -> {run.run_dir}")
            print(f"    {run.command}")
        print(f"results: {out / 'results.md'}")
        return None
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / MANIFEST, {"profile": profile})
    missing = [run for run in runs if results_only and not run.complete()]
    absent = {id(run) for run in missing}
    trained = set() if results_only else train_runs(runs, force=force, wait=not train_only)
    runs = [run for run in runs if id(run) not in absent]
    if not runs:
        raise ReproduceError(f"{out}: no complete run to write results from (--results-only)")
    t_runs = time.perf_counter() - t_start
    if train_only:
        log_progress(
            f"trained {len(trained)} of {len(runs)} runs ({t_runs:.0f} s); no results written"
        )
        return None

    command = _command(
        profile,
        tasks,
        [int(s) for s in seeds],
        list(overrides),
        out=out,
        points=points,
        results_only=results_only,
    )
    options = TABLE1_OPTIONS.get(profile, {})
    cfg = runs[0].config
    first_configs: dict[str, DictConfig] = {}
    for run in runs:
        first_configs.setdefault(run.task, run.config)
    lines = [
        f"# Visual InfoGAIL results: profile `{profile}`",
        "",
        f"Everything below was made by `{command}` (run from the repository root; run folders "
        f"under `runs/`, skipped when complete, so the command resumes). Written "
        f"{datetime.datetime.now().isoformat(timespec='seconds')} on {platform.platform()}, "
        f"{os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"{'CUDA ' + torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'no GPU'}.",
        "",
        "Each run is `infogail-train experiment=<task>[_<row>] "
        f"profile={profile} seed=<s>` (listed in the wall-time table); InfoGAIL's is trained in "
        "stages, each resuming the previous stage's checkpoint after its evaluation, for the "
        "training-progress figure. The checkpoint holds the highway-env envs' generators, so a "
        "resumed stage collects the scenarios an uninterrupted `infogail-train` run collects; "
        "checkpoints written before 2026-12-25 did not, and a run resumed from one draws other "
        "scenarios after the resume: same config and algorithm, not the same numbers (with "
        "`--progress-points 2`, BC init and end, its one resume precedes any iteration).",
        "",
        f"Settings of profile `{profile}` by task (configs/profile/{profile}.yaml after the "
        "task's experiment preset; a task's own cuts, if any, in "
        f"configs/budget/{profile}_<task>.yaml):",
        "",
        settings_markdown(first_configs),
        "",
    ]
    if missing:
        lines += [
            f"**A reproduction in progress:** {len(missing)} planned runs are not trained yet "
            f"and are absent from every table below: {', '.join(r.name for r in missing)} "
            "(the same command without `--results-only` trains them).",
            "",
        ]
    for task in (t for t in tasks if any(r.task == t for r in runs)):
        section = SECTIONS[TASK_PLANS[task].table]
        with torch_threads(int(cfg.get("threads", 1))):
            lines += section(
                task,
                [r for r in runs if r.task == task],
                out=out,
                command=command,
                options=options,
                force=force,
            )
    total = time.perf_counter() - t_start
    lines += [
        "## Wall time",
        "",
        wall_markdown(runs, trained),
        "",
        f"This call: {total:.0f} s in all; it trained {len(trained)} of the {len(runs)} runs "
        f"({t_runs:.0f} s), the rest is tables and figures. A run's train wall time is that of "
        "`run_training` up to its evaluation (the first run of a task includes recording its "
        "demonstrations; a staged InfoGAIL run's is the sum of its stages', each rebuilding its "
        "trainer; a run resumed after a stop adds the time its checkpoint carried, where the "
        "checkpoint keeps it: those written before 2026-12-25 do not); the next column adds the "
        "evaluations, for the runs this command trained (that carried time included, from "
        "2026-12-25 on).",
        "",
    ]
    path = atomic_write_text(out / "results.md", "\n".join(lines))
    log_progress(f"results: {path} ({total:.0f} s)")
    return path


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="infogail-reproduce", description=__doc__.split("\n")[0].split(": ", 1)[1]
    )
    parser.add_argument("--profile", required=True, choices=PROFILES, help="compute budget")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--out", default=None, help="output folder (default: docs/results/<profile>)"
    )
    parser.add_argument(
        "--data-root", default=None, help="root of the demonstration paths (default: cwd)"
    )
    parser.add_argument("--force", action="store_true", help="retrain and refit everything")
    parser.add_argument("--dry-run", action="store_true", help="print the plan, do nothing")
    parser.add_argument(
        "--progress-points",
        type=int,
        default=DEFAULT_PROGRESS_POINTS,
        help="InfoGAIL evaluation points, BC init and end included (1: the end only)",
    )
    parser.add_argument(
        "--algos",
        nargs="+",
        default=None,
        choices=ROWS,
        help="train only these rows' runs (with --train-only; pass, turn: infogail gail bc; "
        "traffic: " + " ".join(TABLE2_ROWS) + ")",
    )
    parser.add_argument(
        "--train-only",
        action="store_true",
        help="train the planned runs and stop (no results.md): to share the training",
    )
    parser.add_argument(
        "--results-only",
        action="store_true",
        help="train nothing: results.md from the complete runs, the others listed as missing",
    )
    parser.add_argument("overrides", nargs="*", help="hydra overrides for every run (KEY=VALUE)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``infogail-reproduce``."""
    args = _parser().parse_args(argv)
    torch.set_num_threads(1)
    try:
        reproduce(
            profile=args.profile,
            tasks=args.tasks,
            seeds=args.seeds,
            out=args.out,
            data_root=args.data_root,
            force=args.force,
            dry_run=args.dry_run,
            overrides=args.overrides,
            points=args.progress_points,
            algos=args.algos,
            train_only=args.train_only,
            results_only=args.results_only,
        )
    except (ReproduceError, FileNotFoundError, ValueError, KeyError) as err:
        print(f"infogail-reproduce: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``infogail-eval``: evaluate a run folder, or draw the paper's Figure 2 from several runs.

infogail-eval RUN_DIR                       # metrics.json + report.md + figures/ in RUN_DIR
infogail-eval --mean-action RUN_DIR         # ... and the rollouts with the mean action
infogail-eval --compare BC_RUN GAIL_RUN INFOGAIL_RUN --out figure2.png
infogail-eval --table RUN [RUN ...]         # a markdown table of the runs' metrics.json
infogail-eval --feedback aux:0:0.1667 RUN   # does the action follow aux[0] (speed / 30) +-5 m/s?
infogail-eval --fit RUN [RUN ...]           # the mean action's bias and R^2 on the demos
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import OmegaConf

__all__ = [
    "evaluate_run",
    "compare_runs",
    "metrics_table",
    "feedback_table",
    "fit_table",
    "main",
]

#: Columns of ``--table``; a task's ``summary_metrics`` go after the first three.
TABLE_COLUMNS = (
    "posterior_accuracy",
    "modes_reproduced",
    "code_consistency",
    "train_wall_time_s",
    "env_frames",
)


def evaluate_run(
    run_dir: str | Path,
    *,
    episodes_per_code: int | None = None,
    seed: int | None = None,
    mean_action: bool = False,
) -> dict:
    """Recompute a run's metrics from its checkpoint and rewrite its report; returns them.

    ``mean_action=True`` adds the rollouts with the policy's mean action
    (``eval.mean_action_rollouts``) under ``"mean_action"``. Keys of the run's ``metrics.json``
    that an evaluation does not compute (its training's: iterations, wall time, stages) are kept.
    """
    from infogail_trl import evaluation
    from infogail_trl.experiment import evaluate_policy, load_run

    run = load_run(run_dir)
    cfg = run.config
    if episodes_per_code is not None:
        cfg.eval.episodes_per_code = int(episodes_per_code)
    if seed is not None:
        cfg.seed = int(seed)
    if mean_action:
        cfg.eval.mean_action_rollouts = True
    metrics = evaluate_policy(
        cfg,
        policy=run.policy,
        posterior=run.posterior if cfg.algo.get("adversarial", True) else None,
        expert=run.expert(),
        return_trajectories=True,
        task=run.task,
    )
    trajectories = metrics.pop("trajectories")
    for key, value in (run.metrics or {}).items():
        if key != "mean_action":  # an evaluation's own scores are never carried over
            metrics.setdefault(key, value)
    run_dir = Path(run_dir)
    torch.save(trajectories, run_dir / "eval_trajectories.pt")
    figures = run.task.figures(trajectories, out_dir=run_dir / "figures", label=str(cfg.algo.name))
    evaluation.write_report(
        run_dir,
        metrics=metrics,
        config_yaml=OmegaConf.to_yaml(cfg),
        figures=figures,
        title=str(cfg.get("name", run_dir.name)),
    )
    return metrics


def compare_runs(run_dirs: Sequence[str | Path], out: str | Path) -> Path:
    """One PNG: the expert, then each run's trajectories coloured by code (paper, Figure 2).

    The figure is the first run's task's :meth:`~infogail_trl.tasks.Task.compare_figure`.
    """
    from infogail_trl.experiment import load_run

    if not run_dirs:
        raise ValueError("compare_runs: give at least one run folder")
    runs = []
    first = None
    for run_dir in run_dirs:
        run = load_run(run_dir)
        first = first or run
        traj = Path(run_dir) / "eval_trajectories.pt"
        if not traj.is_file():
            evaluate_run(run_dir)
        runs.append((str(run.config.algo.name).upper(), torch.load(traj, weights_only=False)))
    return first.task.compare_figure(
        expert=first.expert(),
        runs=runs,
        out=Path(out),
        expert_per_mode=min(int(first.config.eval.episodes_per_code), 10),
    )


def _table_columns(run_dirs: Sequence[str | Path]) -> tuple[str, ...]:
    """The generic columns, with each run's task's summary metrics after the generic ones."""
    from infogail_trl.experiment import build_task

    extra: list[str] = []
    for run_dir in run_dirs:
        cfg_path = Path(run_dir) / "config.yaml"
        if cfg_path.is_file():
            for name in build_task(OmegaConf.load(cfg_path)).summary_metrics:
                if name not in extra:
                    extra.append(name)
    return (*TABLE_COLUMNS[:3], *extra, *TABLE_COLUMNS[3:])


def metrics_table(run_dirs: Sequence[str | Path]) -> str:
    """A markdown table (one row per run, then a mean per algo) of the runs' ``metrics.json``."""
    columns = _table_columns(run_dirs)
    rows, by_algo = [], {}
    for run_dir in run_dirs:
        path = Path(run_dir) / "metrics.json"
        if not path.is_file():
            raise FileNotFoundError(f"metrics_table: no metrics.json in {run_dir}")
        m = json.loads(path.read_text())
        rows.append((str(m.get("algo", "?")), str(m.get("seed", "?")), m))
        by_algo.setdefault(str(m.get("algo", "?")), []).append(m)

    def cell(v):
        if v is None:
            return "n/a"
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    lines = ["| algo | seed | " + " | ".join(columns) + " |"]
    lines.append("|" + "---|" * (len(columns) + 2))
    for algo, seed, m in rows:
        lines.append(f"| {algo} | {seed} | " + " | ".join(cell(m.get(c)) for c in columns) + " |")
    for algo, ms in by_algo.items():
        means = []
        for c in columns:
            vals = [m[c] for m in ms if isinstance(m.get(c), (int, float))]
            means.append(cell(sum(vals) / len(vals)) if vals else "n/a")
        lines.append(f"| **{algo} mean** | {len(ms)} seeds | " + " | ".join(means) + " |")
    return "\n".join(lines)


def feedback_table(
    run_dirs: Sequence[str | Path],
    *,
    key: str,
    index: int,
    shift: float,
    action_index: int = 0,
    states: int = 1000,
    seed: int = 0,
) -> str:
    """A markdown table: per run, whether its demonstrations' action ``action_index`` follows
    ``key[index]`` (correlation over all pairs and within episodes) and whether its policy does
    (the mean action, and its mean change when ``key[index]`` of ``states`` training pairs,
    drawn with ``seed``, is shifted by +-``shift``; the policy holds code 0).
    """
    from infogail_trl.evaluation.feedback import (
        action_input_correlation,
        input_response,
        mean_action,
    )
    from infogail_trl.experiment import load_run

    lines = [
        f"| run | demos: corr(action[{action_index}], {key}[{index}]) | within episodes "
        f"| expert mean action[{action_index}] | policy mean action[{action_index}] "
        f"| policy change at +{shift:g} | at -{shift:g} |",
        "|---|---|---|---|---|---|---|",
    ]
    for run_dir in run_dirs:
        run = load_run(run_dir)
        demos = run.expert("train")
        picked = torch.randperm(demos.shape[0], generator=torch.Generator().manual_seed(seed))
        sample = demos[picked[:states]].clone()
        sample.set(run.latent.out_key, run.latent.one_hot(0).expand(sample.shape[0], -1))
        corr = action_input_correlation(demos, key=key, index=index, action_index=action_index)
        within = action_input_correlation(
            demos, key=key, index=index, action_index=action_index, group_key="episode"
        )
        policy_mean = mean_action(run.policy, sample)[:, action_index].mean()
        up, down = input_response(run.policy, sample, key=key, index=index, shifts=[shift, -shift])
        cells = (corr, within, sample["action"][:, action_index].mean(), policy_mean)
        cells += (up[action_index], down[action_index])
        lines.append(f"| {run_dir} | " + " | ".join(f"{float(c):+.3f}" for c in cells) + " |")
    return "\n".join(lines)


def fit_table(run_dirs: Sequence[str | Path]) -> str:
    """A markdown table: per run and split of its demonstrations (``train``, what it imitated;
    ``heldout``, where it held some out), how well its mean action, averaged over the one-hot
    codes, fits the demonstrations' actions: the mean error (a bias) and R^2 of each action
    dimension (:func:`~infogail_trl.evaluation.feedback.action_fit`).
    """
    from infogail_trl.evaluation.feedback import action_fit, code_averaged_action
    from infogail_trl.experiment import load_run

    lines: list[str] = []
    for run_dir in run_dirs:
        run = load_run(run_dir)
        train, heldout = run.task.split_demos(run.expert("all").reshape(-1))
        splits = {"train": train} if heldout is train else {"train": train, "heldout": heldout}
        codes = torch.stack([run.latent.one_hot(i) for i in range(run.latent.dim)])
        for split, demos in splits.items():
            mean = code_averaged_action(run.policy, demos, code_key=run.latent.out_key, codes=codes)
            fit = action_fit(mean, demos.get("action"))
            if not lines:
                dims = range(len(fit["r2"]))
                lines += [
                    "| run | split | pairs | "
                    + " | ".join(f"action[{i}] mean error | action[{i}] R^2" for i in dims)
                    + " |",
                    "|---|---|---|" + "---|---|" * len(fit["r2"]),
                ]
            pairs = zip(fit["mean_error"], fit["r2"], strict=True)
            cells = [f"{e:+.4f} | {r:.3f}" for e, r in pairs]
            lines.append(f"| {run_dir} | {split} | {demos.shape[0]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _feedback_spec(text: str) -> tuple[str, int, float, int]:
    """``KEY:INDEX:SHIFT[:ACTION]`` of ``--feedback``."""
    parts = text.split(":")
    try:
        if len(parts) not in (3, 4):
            raise ValueError
        action = int(parts[3]) if len(parts) == 4 else 0
        return parts[0], int(parts[1]), float(parts[2]), action
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--feedback: expected KEY:INDEX:SHIFT[:ACTION] (e.g. aux:0:0.1667), got {text!r}"
        ) from None


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``infogail-eval``."""
    parser = argparse.ArgumentParser(prog="infogail-eval", description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run folder(s) written by infogail-train")
    parser.add_argument("--compare", action="store_true", help="draw one comparison figure")
    parser.add_argument("--table", action="store_true", help="print a markdown metrics table")
    parser.add_argument(
        "--feedback",
        type=_feedback_spec,
        metavar="KEY:INDEX:SHIFT[:ACTION]",
        help="print whether the demos' and the policy's action follow one input (feedback_table)",
    )
    parser.add_argument(
        "--fit", action="store_true", help="print the mean action's fit to the demos (fit_table)"
    )
    parser.add_argument("--out", default="figure2.png", help="output PNG of --compare")
    parser.add_argument("--episodes-per-code", type=int, default=None)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument(
        "--mean-action",
        action="store_true",
        help="also roll out with the policy's mean action (metrics['mean_action'])",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        if args.table:
            print(metrics_table(args.runs))
        elif args.feedback:
            key, index, shift, action = args.feedback
            print(feedback_table(args.runs, key=key, index=index, shift=shift, action_index=action))
        elif args.fit:
            print(fit_table(args.runs))
        elif args.compare:
            print(compare_runs(args.runs, args.out))
        else:
            for run in args.runs:
                m = evaluate_run(
                    run,
                    episodes_per_code=args.episodes_per_code,
                    seed=args.seed,
                    mean_action=args.mean_action,
                )
                print(
                    json.dumps(
                        {run: {k: v for k, v in m.items() if not isinstance(v, (list, dict))}}
                    )
                )
    except (FileNotFoundError, ValueError, KeyError) as err:
        print(f"infogail-eval: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

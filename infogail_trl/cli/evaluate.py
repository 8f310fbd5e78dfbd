"""``infogail-eval``: evaluate a run folder, or draw the paper's Figure 2 from several runs.

infogail-eval RUN_DIR                       # metrics.json + report.md + figures/ in RUN_DIR
infogail-eval --compare BC_RUN GAIL_RUN INFOGAIL_RUN --out figure2.png
infogail-eval --table RUN [RUN ...]         # a markdown table of the runs' metrics.json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import OmegaConf

__all__ = ["evaluate_run", "compare_runs", "metrics_table", "main"]

TABLE_COLUMNS = (
    "posterior_accuracy",
    "modes_reproduced",
    "code_consistency",
    "circle_fit_error",
    "train_wall_time_s",
    "env_frames",
)


def evaluate_run(
    run_dir: str | Path, *, episodes_per_code: int | None = None, seed: int | None = None
) -> dict:
    """Recompute a run's metrics from its checkpoint and rewrite its report; returns them."""
    from infogail_trl import evaluation
    from infogail_trl.experiment import evaluate_policy, load_run

    run = load_run(run_dir)
    cfg = run.config
    if episodes_per_code is not None:
        cfg.eval.episodes_per_code = int(episodes_per_code)
    if seed is not None:
        cfg.seed = int(seed)
    metrics = evaluate_policy(
        cfg,
        policy=run.policy,
        posterior=run.posterior if cfg.algo.get("adversarial", True) else None,
        expert=run.expert(),
        return_positions=True,
    )
    positions, code_index = metrics.pop("positions"), metrics.pop("code_index")
    previous = run.metrics or {}
    for key in ("name", "algo", "iterations", "env_frames", "train_wall_time_s", "expert_pairs"):
        if key in previous:
            metrics.setdefault(key, previous[key])
    run_dir = Path(run_dir)
    torch.save({"positions": positions, "code_index": code_index}, run_dir / "eval_trajectories.pt")
    fig = evaluation.trajectory_figure(
        positions,
        code_index,
        run_dir / "figures" / "trajectories.png",
        title=f"{cfg.algo.name}: trajectories by code",
    )
    evaluation.write_report(
        run_dir,
        metrics=metrics,
        config_yaml=OmegaConf.to_yaml(cfg),
        figures=[fig],
        title=str(cfg.get("name", run_dir.name)),
    )
    return metrics


def compare_runs(run_dirs: Sequence[str | Path], out: str | Path) -> Path:
    """One PNG: the expert, then each run's trajectories coloured by code (paper, Figure 2)."""
    from infogail_trl import evaluation
    from infogail_trl.experiment import load_run

    if not run_dirs:
        raise ValueError("compare_runs: give at least one run folder")
    panels = []
    for i, run_dir in enumerate(run_dirs):
        run = load_run(run_dir)
        traj = Path(run_dir) / "eval_trajectories.pt"
        if not traj.is_file():
            evaluate_run(run_dir)
        saved = torch.load(traj, weights_only=False)
        if i == 0:
            expert = run.expert()
            n = min(int(run.config.eval.episodes_per_code), 10)
            episodes = expert.get("episode") if "episode" in expert.keys() else None
            panels.append(_expert_panel(expert, episodes, n))
        panels.append((str(run.config.algo.name).upper(), saved["positions"], saved["code_index"]))
    return evaluation.compare_figure(panels, out)


def _expert_panel(expert, episodes, per_mode: int):
    """Expert trajectories (``per_mode`` of each mode), coloured by their true mode."""
    if episodes is None:
        raise ValueError("compare_runs: the expert demos carry no 'episode' index")
    positions, labels = [], []
    for mode in expert.get("mode").unique().tolist():
        ids = episodes[expert.get("mode") == mode].unique()[:per_mode]
        for e in ids.tolist():
            steps = expert[episodes == e]
            positions.append(steps.get("observation")[:, -2:])
            labels.append(mode)
    length = min(p.shape[0] for p in positions)
    pos = torch.stack([p[:length] for p in positions])
    return ("Expert", pos, torch.tensor(labels), "mode")


def metrics_table(run_dirs: Sequence[str | Path]) -> str:
    """A markdown table (one row per run, then a mean per algo) of the runs' ``metrics.json``."""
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

    lines = ["| algo | seed | " + " | ".join(TABLE_COLUMNS) + " |"]
    lines.append("|" + "---|" * (len(TABLE_COLUMNS) + 2))
    for algo, seed, m in rows:
        lines.append(
            f"| {algo} | {seed} | " + " | ".join(cell(m.get(c)) for c in TABLE_COLUMNS) + " |"
        )
    for algo, ms in by_algo.items():
        means = []
        for c in TABLE_COLUMNS:
            vals = [m[c] for m in ms if isinstance(m.get(c), (int, float))]
            means.append(cell(sum(vals) / len(vals)) if vals else "n/a")
        lines.append(f"| **{algo} mean** | {len(ms)} seeds | " + " | ".join(means) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``infogail-eval``."""
    parser = argparse.ArgumentParser(prog="infogail-eval", description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run folder(s) written by infogail-train")
    parser.add_argument("--compare", action="store_true", help="draw one comparison figure")
    parser.add_argument("--table", action="store_true", help="print a markdown metrics table")
    parser.add_argument("--out", default="figure2.png", help="output PNG of --compare")
    parser.add_argument("--episodes-per-code", type=int, default=None)
    parser.add_argument("--seed", type=int, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        if args.table:
            print(metrics_table(args.runs))
        elif args.compare:
            print(compare_runs(args.runs, args.out))
        else:
            for run in args.runs:
                m = evaluate_run(run, episodes_per_code=args.episodes_per_code, seed=args.seed)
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

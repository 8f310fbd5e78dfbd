"""Does a driving run's critic D read the noise of the previous actions in ``aux``? (a diagnostic)

On demonstrations recorded with intended labels (DART-style), ``aux`` holds the previous
*executed* actions (command + injected noise) while the recorded action is the command, so a
critic could tell the expert's pairs from the policy's by that noise alone. On the run's
held-out expert pairs this prints D's mean score as recorded and with ``aux``'s previous actions
(entries 1-4: acceleration and steering at t-1 and t-2) replaced by the previous steps' labels,
the change (mean and mean absolute), D's sd over the pairs, and, for scale, the gap between
D's mean score on the expert's and on the generated pairs over the run's last 10 iterations
(``logs/scalars/critic_expert.csv``, ``critic_generated.csv``).

    .venv/bin/python bench/critic_previous_actions.py outputs/turn_dart/runs/turn_infogail/seed0
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import torch

from infogail_trl import load_run
from infogail_trl.experiment import load_expert_demos

_PREVIOUS = {1: 1, 3: 2}  # aux index of the action at t-1 and t-2 -> lag


def labels_as_previous_actions(aux: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``aux`` of one episode ``[T, 6]`` with its previous actions set to the labels ``action``
    ``[T, 2]`` of the steps before (steps with no such step keep theirs)."""
    out = aux.clone()
    for start, lag in _PREVIOUS.items():
        out[lag:, start : start + action.shape[-1]] = action[:-lag]
    return out


def _last_mean(path: Path, last: int = 10) -> float:
    with path.open() as f:
        values = [float(row[1]) for row in csv.reader(f)][-last:]
    return sum(values) / len(values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="driving run folders (InfoGAIL or GAIL)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run_dir in args.runs:
        run = load_run(run_dir)
        demos = load_expert_demos(run.config, task=run.task, split="heldout")
        smoothed = demos.clone()
        for episode in demos["episode"].unique():
            rows = (demos["episode"] == episode).nonzero().squeeze(-1)
            smoothed["aux"][rows] = labels_as_previous_actions(
                demos["aux"][rows], demos["action"][rows]
            )
        key = run.critic.out_keys[0]
        with torch.no_grad():
            recorded = run.critic(demos.clone())[key].squeeze(-1)
            labels = run.critic(smoothed)[key].squeeze(-1)
        scalars = Path(run_dir) / "logs" / "scalars"
        gap = _last_mean(scalars / "critic_expert.csv") - _last_mean(
            scalars / "critic_generated.csv"
        )
        change = labels - recorded
        print(
            f"{run_dir}: {demos.shape[0]} held-out pairs; D {recorded.mean():.4f} as recorded, "
            f"{labels.mean():.4f} with labels as previous actions (change {change.mean():+.4f}, "
            f"mean |change| {change.abs().mean():.4f}); D sd {recorded.std():.4f}; "
            f"expert - generated, last 10 iterations {gap:+.4f}"
        )


if __name__ == "__main__":
    main()

"""Where turn rollouts lose their lane (a diagnostic, not a benchmark).

For each code of a trained turn run (its ``eval_trajectories.pt``, written by the evaluation) and,
with ``--demos``, for each mode of the expert demonstrations: how many episodes the task's
classifier assigns to each lane (``turn_lane``: >= 90 % of the steps from the curve on), how
many keep >= 90 % of their steps in one lane in the arc alone (x >= curve start, y > -radius) and
in the exit straight alone (y <= -radius), the lane changes from the curve on, the sd of the
lateral offset in its lane over the arc steps, and the mean speed at steps 0, 40 and 80 (of the
episodes still running). Crashed episodes are counted like the others.

With ``--demos`` it also measures how visible the expert's lateral feedback is in the recorded
steering: the least-squares slope (steering per m of lateral offset in the lane) and the
correlation over the arc steps of all demonstrations pooled, and within each demonstration
(each one's own means removed); and the sd of the demonstrations' mean offsets against the sd
within them. A per-demonstration hidden bias spreads the pooled offsets and hides the slope.

    .venv/bin/python bench/turn_lanes.py --runs docs/results/cpu/runs/turn_infogail/seed1 \\
        --demos data/demos/turn_e40_h100_s0.mcap
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable

import numpy as np
import torch

from infogail_trl.data import iter_episodes
from infogail_trl.envs.driving import EGO_FIELDS, TurnEnv
from infogail_trl.experts.driving import turn_lane

_STEER = 1  # action = [acceleration, steering]
_X, _Y, _LANE, _LATERAL, _SPEED = (
    EGO_FIELDS.index(k) for k in ("x", "y", "lane", "lateral", "speed")
)
SPEED_STEPS = (0, 40, 80)
_CONFIG = TurnEnv.default_config()
CURVE_X, RADIUS = float(_CONFIG["straight"]), float(_CONFIG["radius"])


def arc_steps(ego: np.ndarray) -> np.ndarray:
    """The steps of ``ego`` ``[T, len(EGO_FIELDS)]`` in the arc (x >= curve start, y > -radius)."""
    return (ego[:, _X] >= CURVE_X) & (ego[:, _Y] > -RADIUS)


def lane_summary(
    episodes: Iterable[np.ndarray], crashed: Iterable[bool] | None = None
) -> dict[str, object]:
    """Counts over ``episodes`` (each ``[T, len(EGO_FIELDS)]``), as the module docstring says;
    a ``crashed`` episode is classified as no lane (as the metrics do)."""
    verdict, arc, exit_, changes = {0: 0, 1: 0, -1: 0}, {0: 0, 1: 0}, {0: 0, 1: 0}, []
    arc_lateral, speeds = [], {t: [] for t in SPEED_STEPS}
    episodes = list(episodes)
    crashed = [False] * len(episodes) if crashed is None else list(crashed)
    for ego, crash in zip(episodes, crashed, strict=True):
        for t in SPEED_STEPS:
            if t < len(ego):
                speeds[t].append(float(ego[t, _SPEED]))
        verdict[-1 if crash else turn_lane(ego, curve_x=CURVE_X)] += 1
        x, y, lane = ego[:, _X], ego[:, _Y], ego[:, _LANE]
        in_arc = arc_steps(ego)
        for counts, part in ((arc, in_arc), (exit_, y <= -RADIUS)):
            held = turn_lane(ego[part], curve_x=-np.inf, min_steps=1)  # >= 90 % in one lane
            if held >= 0:
                counts[held] += 1
        arc_lateral.append(ego[in_arc, _LATERAL])
        after = lane[x >= CURVE_X]
        changes.append(int((np.diff(after) != 0).sum()) if len(after) > 1 else 0)
    return {
        "episodes": len(changes),
        "classified (inner, outer, none)": (verdict[0], verdict[1], verdict[-1]),
        "arc held (inner, outer)": (arc[0], arc[1]),
        "exit held (inner, outer)": (exit_[0], exit_[1]),
        "lane changes from the curve on (mean)": round(float(np.mean(changes)), 2),
        "arc lateral offset sd [m]": round(float(np.concatenate(arc_lateral).std()), 2),
        "speed at steps 0, 40, 80 [m/s]": tuple(
            round(float(np.mean(v)), 1) if v else None for v in speeds.values()
        ),
    }


def _slope_and_correlation(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / (x * x).sum()), float(np.corrcoef(x, y)[0, 1])


def steering_feedback(episodes: Iterable[tuple[np.ndarray, np.ndarray]]) -> dict[str, object]:
    """Steering against lateral offset over the arc steps of ``episodes`` (``(ego, action)``
    pairs), pooled and within each episode, as the module docstring says."""
    lateral, steer, lateral_within, steer_within, means = [], [], [], [], []
    for ego, action in episodes:
        in_arc = arc_steps(ego)
        if in_arc.sum() < 2:
            continue
        x, y = ego[in_arc, _LATERAL], action[in_arc, _STEER]
        lateral.append(x)
        steer.append(y)
        lateral_within.append(x - x.mean())
        steer_within.append(y - y.mean())
        means.append(x.mean())
    pooled = _slope_and_correlation(np.concatenate(lateral), np.concatenate(steer))
    within = _slope_and_correlation(np.concatenate(lateral_within), np.concatenate(steer_within))
    return {
        "demonstrations": len(means),
        "steering per m lateral, pooled (slope, corr)": tuple(round(v, 3) for v in pooled),
        "steering per m lateral, within demos (slope, corr)": tuple(round(v, 3) for v in within),
        "lateral sd of demo means / within demos [m]": (
            round(float(np.std(means)), 3),
            round(float(np.concatenate(lateral_within).std()), 3),
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", nargs="*", default=[], help="turn run folders")
    parser.add_argument("--demos", help="a turn demonstration file")
    args = parser.parse_args()
    for run in args.runs:
        t = torch.load(f"{run}/eval_trajectories.pt", weights_only=False)
        ego, codes, length = t["ego"].numpy(), t["code_index"].numpy(), t["length"].numpy()
        # `length`: the rows of the first episode (DrivingTask.trajectories)
        crashed = t["crashed"].numpy()
        for code in np.unique(codes):
            picked = np.flatnonzero(codes == code)
            rows = [ego[e, : int(length[e])] for e in picked]
            print(f"{run} code {code}: {lane_summary(rows, crashed[picked])}")
    if args.demos:
        by_mode: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        for episode in iter_episodes(args.demos, keys=["ego", "action", "mode"]):
            pair = (episode["ego"].numpy(), episode["action"].numpy())
            by_mode.setdefault(int(episode["mode"][0]), []).append(pair)
        for mode, pairs in sorted(by_mode.items()):
            print(f"{args.demos} mode {mode}: {lane_summary(ego for ego, _ in pairs)}")
            print(f"{args.demos} mode {mode}: {steering_feedback(pairs)}")
        every = [pair for pairs in by_mode.values() for pair in pairs]
        print(f"{args.demos} all modes: {steering_feedback(every)}")


if __name__ == "__main__":
    main()

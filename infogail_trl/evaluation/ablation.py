"""The paper's Table 2 (section 4.5): rollout distance before a crash, per ablation row.

- :func:`distance_metrics`: a batch of episodes' distances as crash rate, mean, median, std.
- :func:`table2_rows`: per row (BC, GAIL, InfoGAIL\\RB, ...), the seeds' runs summarised.
- :func:`table2_markdown`: the table, with the paper's numbers beside ours.
- :func:`table2_targets`: the paper's ordering, checked on the measured means.
- :func:`read_scalar_curve`, :func:`learning_curves_figure`: distance per iteration (the
  training batches' ``rollout/mean_distance``), every row in one figure.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "PAPER_TABLE2",
    "TABLE2_LABELS",
    "TABLE2_ORDER",
    "distance_metrics",
    "learning_curves_figure",
    "read_scalar_curve",
    "table2_markdown",
    "table2_rows",
    "table2_targets",
]

#: The paper's Table 2 (average rollout distance, TORCS; its units are not stated).
PAPER_TABLE2 = {
    "bc": 701.83,
    "gail": 914.45,
    "no_rb": 1031.13,
    "no_ra": 1123.89,
    "no_wgan": 1177.72,
    "infogail": 1226.68,
    "expert": 1203.51,
}
#: Rows in the paper's order.
TABLE2_ORDER = ("bc", "gail", "no_rb", "no_ra", "no_wgan", "infogail", "expert")
TABLE2_LABELS = {
    "bc": "Behavior Cloning",
    "gail": "GAIL",
    "no_rb": "InfoGAIL \\ RB",
    "no_ra": "InfoGAIL \\ RA",
    "no_wgan": "InfoGAIL \\ WGAN",
    "infogail": "InfoGAIL (all techniques)",
    "expert": "Expert (scripted; paper: human)",
}
#: The ablations of InfoGAIL (each removes one technique).
_ABLATIONS = ("no_rb", "no_ra", "no_wgan")


def distance_metrics(distances: Sequence[float], crashed: Sequence[bool]) -> dict[str, float]:
    """``crash_rate`` and the ``mean``, ``median`` and ``std`` (population) of ``distances``
    (one per episode; no episode: NaN).

    Example:
        >>> m = distance_metrics([100.0, 300.0, 200.0], [True, False, False])
        >>> round(m["crash_rate"], 3), m["mean_distance"], m["median_distance"]
        (0.333, 200.0, 200.0)
    """
    if len(distances) != len(crashed):
        raise ValueError(
            f"distance_metrics: {len(distances)} distances but {len(crashed)} crash flags"
        )
    d = np.asarray(distances, dtype=float) if len(distances) else np.asarray([np.nan])
    return {
        "crash_rate": float(np.mean(crashed)) if len(crashed) else float("nan"),
        "mean_distance": float(d.mean()),
        "median_distance": float(np.median(d)),
        "std_distance": float(d.std()),
    }


def table2_rows(runs: Mapping[str, Sequence[Mapping[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Per row: the seeds' ``metrics.json`` (each with ``mean_distance``, ``crash_rate`` and
    the per-episode ``distances``) summarised: ``mean`` and ``sd`` (sample, over seeds) of the
    per-seed mean distances, ``median`` and ``std`` of every episode pooled, the mean
    ``crash_rate``, ``seeds`` and ``episodes``. Rows without runs are left out.

    Example:
        >>> rows = table2_rows({"bc": [
        ...     {"mean_distance": 100.0, "crash_rate": 1.0, "distances": [90.0, 110.0]},
        ...     {"mean_distance": 300.0, "crash_rate": 0.5, "distances": [200.0, 400.0]}]})
        >>> rows["bc"]["mean"], round(rows["bc"]["sd"], 1), rows["bc"]["median"]
        (200.0, 141.4, 155.0)
    """
    out = {}
    for name, metrics in runs.items():
        if not metrics:
            continue
        means = np.asarray([float(m["mean_distance"]) for m in metrics])
        pooled = np.asarray([d for m in metrics for d in m.get("distances", [])], dtype=float)
        out[name] = {
            "mean": float(means.mean()),
            "sd": float(means.std(ddof=1)) if len(means) > 1 else None,
            "median": float(np.median(pooled)) if pooled.size else None,
            "std": float(pooled.std()) if pooled.size else None,
            "crash_rate": float(np.mean([float(m["crash_rate"]) for m in metrics])),
            "seeds": len(metrics),
            "episodes": int(pooled.size),
        }
    return out


def table2_markdown(
    rows: Mapping[str, Mapping[str, Any]], *, paper: Mapping[str, float] = PAPER_TABLE2
) -> str:
    """Table 2 as markdown: per row (paper's order), our distance (mean ± sd over seeds of the
    per-seed means), the pooled median and std, the crash rate, and the paper's number.

    Example:
        >>> print(table2_markdown({"bc": {"mean": 200.0, "sd": 10.0, "median": 190.0,
        ...     "std": 50.0, "crash_rate": 0.9, "seeds": 3, "episodes": 60}}).splitlines()[2])
        | Behavior Cloning | 200.0 ± 10.0 | 190.0 | 50.0 | 0.90 | 3 x 20 | 701.83 |
    """
    lines = [
        "| method | distance [m], mean ± sd over seeds | median (all episodes) | std (all "
        "episodes) | crash / off-road rate | seeds x episodes | paper (TORCS) |",
        "|---|---|---|---|---|---|---|",
    ]

    def num(value: float | None) -> str:
        return "-" if value is None else f"{value:.1f}"

    for name in (n for n in TABLE2_ORDER if n in rows):
        r = rows[name]
        mean = num(r["mean"]) + ("" if r.get("sd") is None else f" ± {r['sd']:.1f}")
        per_seed = r["episodes"] // max(r["seeds"], 1)
        lines.append(
            f"| {TABLE2_LABELS[name]} | {mean} | {num(r.get('median'))} | {num(r.get('std'))} | "
            f"{r['crash_rate']:.2f} | {r['seeds']} x {per_seed} | "
            f"{paper.get(name, '-')} |"
        )
    return "\n".join(lines)


def table2_targets(rows: Mapping[str, Mapping[str, Any]]) -> list[tuple[str, str, bool]]:
    """The paper's ordering on the measured mean distances: ``(target, measured, met)`` for
    each target whose rows were measured.

    Example:
        >>> t = table2_targets({"bc": {"mean": 300.0}, "gail": {"mean": 400.0}})
        >>> t[0]
        ('GAIL beyond BC', '400.0 vs 300.0', True)
    """
    mean = {name: float(r["mean"]) for name, r in rows.items()}
    targets = []
    if "gail" in mean and "bc" in mean:
        targets.append(
            ("GAIL beyond BC", f"{mean['gail']:.1f} vs {mean['bc']:.1f}", mean["gail"] > mean["bc"])
        )
    variants = [n for n in ("infogail", *_ABLATIONS) if n in mean]
    if "gail" in mean and variants:
        beyond = [n for n in variants if mean[n] > mean["gail"]]
        targets.append(
            (
                "every InfoGAIL variant beyond GAIL",
                ", ".join(f"{TABLE2_LABELS[n]} {mean[n]:.1f}" for n in variants)
                + f" vs GAIL {mean['gail']:.1f}",
                len(beyond) == len(variants),
            )
        )
    for name in (n for n in _ABLATIONS if n in mean and "infogail" in mean):
        targets.append(
            (
                f"InfoGAIL at least as far as {TABLE2_LABELS[name]}",
                f"{mean['infogail']:.1f} vs {mean[name]:.1f}",
                mean["infogail"] >= mean[name],
            )
        )
    if "infogail" in mean and "expert" in mean and mean["expert"] > 0:
        ratio = mean["infogail"] / mean["expert"]
        targets.append(
            (
                "InfoGAIL within 10 % of the expert's distance",
                f"{mean['infogail']:.1f} vs {mean['expert']:.1f} ({ratio:.2f} x)",
                abs(ratio - 1.0) <= 0.1,
            )
        )
    return targets


def read_scalar_curve(
    run_dir: str | os.PathLike[str], name: str = "rollout/mean_distance"
) -> tuple[np.ndarray, np.ndarray]:
    """``(iterations, values)`` of a run's CSV log ``logs/scalars/<name>.csv`` (torchrl's
    ``CSVLogger``: ``step,value`` rows); a step logged twice keeps its last value.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()); (d / "logs/scalars/rollout").mkdir(parents=True)
        >>> _ = (d / "logs/scalars/rollout/mean_distance.csv").write_text("1,10.0\\n2,12.5\\n")
        >>> read_scalar_curve(d)
        (array([1, 2]), array([10. , 12.5]))
    """
    path = Path(run_dir) / "logs" / "scalars" / f"{name}.csv"
    if not path.is_file():
        raise FileNotFoundError(f"read_scalar_curve: {path} does not exist (no {name!r} logged)")
    values: dict[int, float] = {}
    with open(path, newline="") as f:
        for lineno, row in enumerate(csv.reader(f), start=1):
            if not row:
                continue
            try:
                values[int(float(row[0]))] = float(row[1])
            except (ValueError, IndexError) as err:
                raise ValueError(
                    f"read_scalar_curve: {path}, line {lineno}: expected 'step,value', got {row}"
                ) from err
    steps = np.asarray(sorted(values), dtype=int)
    return steps, np.asarray([values[s] for s in steps], dtype=float)


def learning_curves_figure(
    curves: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]],
    *,
    out: str | os.PathLike[str],
    levels: Mapping[str, float] | None = None,
    ylabel: str = "distance before a crash [m]",
    title: str = "",
) -> Path:
    """One PNG: per row, the mean over its seeds' curves (iterations common to all of them),
    with the seeds' range shaded; ``levels`` (e.g. BC, the expert) as horizontal lines.

    Example:
        >>> import tempfile
        >>> it = np.arange(1, 4)
        >>> path = learning_curves_figure({"gail": [(it, it * 10.0), (it, it * 12.0)]},
        ...     levels={"expert": 50.0}, out=Path(tempfile.mkdtemp()) / "curves.png")
        >>> path.stat().st_size > 1000
        True
    """
    from infogail_trl.evaluation.figures import new_figure, save_figure

    fig, (ax,) = new_figure(1, size=5.0)
    fig.set_size_inches(8.0, 5.0)
    for name, seeds in curves.items():
        seeds = [(np.asarray(s), np.asarray(v)) for s, v in seeds if len(s)]
        if not seeds:
            continue
        common = sorted(set.intersection(*(set(s.tolist()) for s, _ in seeds)))
        if not common:
            continue
        stack = np.stack([v[np.isin(s, common)] for s, v in seeds])
        label = f"{TABLE2_LABELS.get(name, name)} ({len(seeds)} seeds)"
        (line,) = ax.plot(common, stack.mean(0), label=label)
        if len(seeds) > 1:
            ax.fill_between(common, stack.min(0), stack.max(0), color=line.get_color(), alpha=0.15)
    for i, (name, value) in enumerate((levels or {}).items()):
        ax.axhline(
            value, linestyle="--", color=f"C{7 + i}", label=f"{TABLE2_LABELS.get(name, name)}"
        )
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(loc="lower right", fontsize="small")
    return save_figure(fig, out)

"""How separable are the driving modes? Table 1's classifiers of single (frame, aux, action) pairs.

A command line over :func:`infogail_trl.evaluation.mode_classifier_table`: for each demo file and
split seed, 70 % of each mode's demonstrations train and 30 % are held out (by demonstration,
never by step); chance, K-means and PCA (unsupervised) and an SVM and a small CNN (supervised,
with the true modes) are fitted on the train split, matched to the modes there, and scored on
the held-out split. The supervised rows are the ceiling of a posterior's accuracy on these demos;
the paper (pass, Table 1): chance 0.50, K-means 0.554, PCA 0.617, SVM 0.858, CNN 0.908.

    .venv/bin/python bench/separability.py --demos data/demos/pass_e40_h100_s0.mcap
    .venv/bin/python bench/separability.py --demos a.mcap --seeds 0 1 2 --out sep.jsonl --markdown

One JSON line per (file, seed): ``chance``, ``kmeans``, ``pca``, ``svm``, ``cnn`` (held-out
accuracy) and ``<method>_s`` (seconds to fit and score); ``--markdown`` then prints one table
per file (the seeds as columns).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from infogail_trl.data import load_demos
from infogail_trl.evaluation import METHODS, mode_classifier_markdown, mode_classifier_table

KEYS = ["pixels_small", "aux", "action", "mode"]
_ROWS = ("chance", *METHODS)


def measure(
    path: str, *, seed: int = 0, epochs: int = 15, methods: tuple[str, ...] = METHODS
) -> tuple[dict, dict]:
    """``(row, table)``: one file and split seed's JSON row and its full table."""
    demos = load_demos(path, keys=KEYS)
    table = mode_classifier_table(
        demos, methods=methods, seed=seed, options={"cnn": {"epochs": epochs}}
    )
    row = {
        "demos": str(path),
        "seed": seed,
        "episodes": table["episodes"]["train"] + table["episodes"]["heldout"],
        "train_steps": table["steps"]["train"],
        "test_steps": table["steps"]["heldout"],
    }
    rows = table["rows"]
    row.update({name: round(r["accuracy"], 4) for name, r in rows.items()})
    row.update({f"{name}_s": round(r["seconds"], 1) for name, r in rows.items() if "seconds" in r})
    return row, table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demos", nargs="+", required=True, help="demonstration files")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="split seeds")
    parser.add_argument("--epochs", type=int, default=15, help="CNN epochs")
    parser.add_argument(
        "--methods", nargs="+", choices=METHODS, default=list(METHODS), help="baselines to fit"
    )
    parser.add_argument("--out", default=None, help="JSON-lines file; rows there are skipped")
    parser.add_argument(
        "--markdown", action="store_true", help="print a markdown table per file at the end"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    done: dict[tuple[str, int], dict] = {}
    if args.out and Path(args.out).exists():
        for line in Path(args.out).read_text().splitlines():
            row = json.loads(line)
            done[(row["demos"], row["seed"])] = row
    tables: dict[str, list[dict]] = {}
    for path in args.demos:
        for seed in args.seeds:
            if (str(path), seed) in done:
                row = done[(str(path), seed)]
                table = {"seed": seed, "rows": {k: {"accuracy": row[k]} for k in _ROWS if k in row}}
            else:
                row, table = measure(path, seed=seed, epochs=args.epochs, methods=args.methods)
                print(json.dumps(row), flush=True)
                if args.out:
                    with open(args.out, "a") as f:
                        f.write(json.dumps(row) + "\n")
            tables.setdefault(str(path), []).append(table)
    if args.markdown:
        for path, per_seed in tables.items():
            print(f"\n{path}\n\n{mode_classifier_markdown(per_seed, paper=True)}")


if __name__ == "__main__":
    main()

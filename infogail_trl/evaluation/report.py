"""The run report: ``metrics.json`` and ``report.md`` (metrics table, figures, config)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from infogail_trl._atomic import atomic_write_text

__all__ = ["REQUIRED_METRICS", "write_report"]

#: Keys every ``metrics.json`` written by :func:`write_report` must hold (issue 2, item 9).
REQUIRED_METRICS = ("posterior_accuracy", "modes_reproduced", "code_consistency")


def _jsonable(value: Any, where: str = "metrics") -> Any:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().tolist()
    elif isinstance(value, np.ndarray | np.generic):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _jsonable(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"write_report: {where} is not JSON-serialisable ({type(value).__name__})")


def _cell(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list | dict):
        return "`" + json.dumps(value, separators=(",", ":")) + "`"
    return str(value)


def write_report(
    run_dir: Path | str,
    *,
    metrics: dict[str, Any],
    config_yaml: str = "",
    figures: Sequence[Path | str] = (),
    title: str = "InfoGAIL run",
) -> Path:
    """Write ``report.md`` (metrics table, config, figures) and ``metrics.json`` into ``run_dir``.

    Both files are written atomically (temp file, then :func:`os.replace`). Tensors and numpy
    values in ``metrics`` become plain numbers or lists, non-finite floats become ``null``.
    ``metrics`` must hold :data:`REQUIRED_METRICS`. Returns the path of ``report.md``.

    Example:
        >>> import json, tempfile, pathlib
        >>> run = pathlib.Path(tempfile.mkdtemp())
        >>> m = {"posterior_accuracy": 0.97, "modes_reproduced": 3, "code_consistency": 1.0}
        >>> write_report(run, metrics=m, config_yaml="seed: 0\\n", title="demo").name
        'report.md'
        >>> json.loads((run / "metrics.json").read_text())["modes_reproduced"]
        3
        >>> _ = write_report(run, metrics={**m, "mean_action": {"crash_rate": 0.25}})
        >>> "| mean_action.crash_rate | 0.25 |" in (run / "report.md").read_text()
        True
    """
    run_dir = Path(run_dir)
    missing = [k for k in REQUIRED_METRICS if k not in metrics]
    if missing:
        raise KeyError(f"write_report: metrics lack the required keys {missing}")
    clean = _jsonable(dict(metrics))
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "metrics.json", json.dumps(clean, indent=2, allow_nan=False) + "\n")

    lines = [f"# {title}", "", "## Metrics", "", "| metric | value |", "|---|---|"]
    ordered = list(REQUIRED_METRICS) + [k for k in clean if k not in REQUIRED_METRICS]
    skipped = ("trajectory_mode",)
    for key in (k for k in ordered if k not in skipped):
        value = clean[key]
        if isinstance(value, dict):  # a group of metrics (e.g. mean_action): one row each
            rows = [(f"{key}.{k}", v) for k, v in value.items() if k not in skipped]
        else:
            rows = [(key, value)]
        lines += [f"| {name} | {_cell(v)} |" for name, v in rows]
    lines += ["", "Full metrics: [metrics.json](metrics.json)", ""]
    if figures:
        lines += ["## Figures", ""]
        for fig in figures:
            fig = Path(fig)
            try:
                link = fig.resolve().relative_to(run_dir.resolve()).as_posix()
            except ValueError:
                link = fig.resolve().as_posix()
            lines += [f"![{fig.stem}]({link})", ""]
    if config_yaml:
        lines += ["## Config", "", "```yaml", config_yaml.rstrip("\n"), "```", ""]
    report = run_dir / "report.md"
    atomic_write_text(report, "\n".join(lines))
    return report

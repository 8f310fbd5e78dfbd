"""infogail_trl.evaluation.figures and .report: PNG figures, report.md and metrics.json."""

from __future__ import annotations

import json

import pytest
import torch

from infogail_trl.evaluation import (
    REQUIRED_METRICS,
    circle_mode_metrics,
    compare_figure,
    trajectory_figure,
    trajectory_positions,
    write_report,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_figures_are_png(tmp_path, demos):
    pos, mode = trajectory_positions(demos), demos["mode"][:, 0]
    one = trajectory_figure(pos, mode, tmp_path / "sub" / "expert.png", title="Expert")
    assert one.read_bytes().startswith(PNG_MAGIC) and one.stat().st_size > 1000
    straight = torch.arange(129.0)[None, :, None] * 0.01 * torch.ones(3, 1, 2)
    many = compare_figure(
        [("Expert", pos, mode, "mode"), ("BC", straight, torch.arange(3)), ("InfoGAIL", pos, mode)],
        tmp_path / "figure2.png",
    )
    assert many.read_bytes().startswith(PNG_MAGIC) and many.stat().st_size > 1000
    with pytest.raises(ValueError, match="panel 1"):
        compare_figure([("a", pos, mode), ("b", pos, mode[:2])], tmp_path / "bad.png")


def test_write_report(tmp_path, demos):
    metrics = circle_mode_metrics(trajectory_positions(demos), demos["mode"][:, 0], num_codes=3)
    metrics.update(posterior_accuracy=0.98, extra=torch.tensor(0.5), bad=float("nan"))
    fig = trajectory_figure(
        trajectory_positions(demos), demos["mode"][:, 0], tmp_path / "figures" / "expert.png"
    )
    report = write_report(
        tmp_path,
        metrics=metrics,
        config_yaml="seed: 0\nalgo: infogail\n",
        figures=[fig],
        title="Circles",
    )
    loaded = json.loads((tmp_path / "metrics.json").read_text())
    for key in REQUIRED_METRICS:
        assert key in loaded
    assert loaded["posterior_accuracy"] == 0.98 and loaded["modes_reproduced"] == 3
    assert loaded["extra"] == 0.5 and loaded["bad"] is None
    text = report.read_text()
    assert text.startswith("# Circles")
    assert "| code_consistency | 1 |" in text
    assert "figures/expert.png" in text and "algo: infogail" in text
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    with pytest.raises(KeyError, match="code_consistency"):
        write_report(tmp_path, metrics={"posterior_accuracy": 1.0, "modes_reproduced": 3})

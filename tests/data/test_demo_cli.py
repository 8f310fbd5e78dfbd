"""infogail-record, infogail-demos and ensure_circles_demos."""

from __future__ import annotations

import json

import pytest
import torch

from infogail_trl.cli import demos as demos_cli
from infogail_trl.cli import record as record_cli
from infogail_trl.data import (
    FORMAT_VERSION,
    DemoTruncatedError,
    ensure_circles_demos,
    load_demos,
    read_demo_metadata,
)
from infogail_trl.data import recorders as recorders_module
from infogail_trl.experts import collect_circles_demos


def test_record_round_trip(tmp_path, capsys):
    out = tmp_path / "circles.mcap"
    argv = ["--env", "circles", "--episodes-per-mode", "2", "--horizon", "12", "--seed", "3"]
    assert record_cli.main([*argv, "--out", str(out), "--compression", "lz4"]) == 0
    assert f"wrote {out}: 6 episodes, 72 steps" in capsys.readouterr().out
    demos = load_demos(out)
    expected = collect_circles_demos(episodes_per_mode=2, horizon=12, seed=3).reshape(-1)
    for key in ("observation", "action", "mode", ("next", "observation"), ("next", "done")):
        assert torch.equal(demos[key], expected[key]), key
    assert demos["episode"].tolist() == [e for e in range(6) for _ in range(12)]
    meta = read_demo_metadata(out)
    assert meta["env_id"] == "circles" and meta["seed"] == 3
    assert meta["mode_names"] == ["small_left", "small_right", "large_left"]
    assert meta["env_config"] == {"horizon": 12, "speed": 0.02, "start_noise": 0.0}
    assert meta["recorder"]["config"]["episodes_per_mode"] == 2
    # an existing file is not replaced without --overwrite
    assert record_cli.main([*argv, "--out", str(out)]) == 1
    assert "exists" in capsys.readouterr().err
    assert record_cli.main([*argv, "--out", str(out), "--overwrite", "--seed", "4"]) == 0
    assert read_demo_metadata(out)["seed"] == 4
    with pytest.raises(SystemExit):
        record_cli.main(["--env", "highway", "--out", str(tmp_path / "x.mcap")])


def test_demos_info_prints_a_correct_summary(tmp_path, capsys):
    out = tmp_path / "c.mcap"
    assert record_cli.main(["--episodes-per-mode", "2", "--horizon", "8", "--out", str(out)]) == 0
    capsys.readouterr()
    assert demos_cli.main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert lines[0] == f"file: {out}"
    assert lines[1] == "status: complete"
    assert f"format_version: {FORMAT_VERSION}" in lines[2] and "compression: zstd" in lines[2]
    assert lines[3] == "episodes: 6   steps: 48 (length min 8, mean 8.0, max 8)"
    assert lines[4:8] == [
        "modes:",
        "  0 small_left: 2 episode(s)",
        "  1 small_right: 2 episode(s)",
        "  2 large_left: 2 episode(s)",
    ]
    keys = lines[lines.index("keys:") + 1 : lines.index("metadata:")]
    assert [line.split() for line in keys] == [
        ["action", "float32", "[2]"],
        ["done", "bool", "[1]"],
        ["mode", "int64", "[]"],
        ["next/done", "bool", "[1]"],
        ["next/observation", "float32", "[10]"],
        ["next/reward", "float32", "[1]"],
        ["next/terminated", "bool", "[1]"],
        ["next/truncated", "bool", "[1]"],
        ["observation", "float32", "[10]"],
        ["terminated", "bool", "[1]"],
        ["truncated", "bool", "[1]"],
    ]
    meta = lines[lines.index("metadata:") + 1 :]
    assert '  env_id: "circles"' in meta and "  seed: 0" in meta
    assert '  mode_names: ["small_left", "small_right", "large_left"]' in meta

    assert demos_cli.main(["info", "--json", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["episodes"] == 6 and report["steps"] == 48 and report["complete"]
    assert report["keys"]["next/observation"] == {"dtype": "float32", "shape": [10]}
    assert [m["episodes"] for m in report["modes"]] == [2, 2, 2]

    # a truncated copy: the summary says so; check fails
    cut = tmp_path / "cut.mcap"
    data = out.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert demos_cli.main(["info", str(cut)]) == 0
    text = capsys.readouterr().out
    assert "status: TRUNCATED" in text and "1 incomplete episode(s) lost" in text
    assert demos_cli.main(["check", str(out), str(cut)]) == 1
    report = capsys.readouterr().out.splitlines()
    assert report[0] == f"ok {out}: 6 episodes, 48 steps"
    assert report[1].startswith(f"truncated {cut}")
    broken = tmp_path / "broken.mcap"
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    broken.write_bytes(bytes(flipped))
    assert demos_cli.main(["check", str(broken)]) == 1
    assert f"error: {broken}" in capsys.readouterr().err


def test_ensure_circles_demos_generates_once_and_reuses(tmp_path, monkeypatch):
    calls = []
    real = recorders_module.record_demos

    def counting(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(recorders_module, "record_demos", counting)
    path = tmp_path / "sub" / "circles.mcap"
    config = {"episodes_per_mode": 2, "horizon": 10, "speed": 0.03, "seed": 5}
    first = ensure_circles_demos(path, **config)
    stat = first.stat()
    second = ensure_circles_demos(str(path), **config)
    assert first == second == path and len(calls) == 1 and calls[0]["atomic"]
    assert second.stat().st_mtime_ns == stat.st_mtime_ns and second.stat().st_ino == stat.st_ino
    assert sorted(p.name for p in path.parent.iterdir()) == ["circles.mcap"]  # no temp file left
    demos = load_demos(path)
    assert demos.batch_size == torch.Size([60])
    expected = collect_circles_demos(episodes_per_mode=2, horizon=10, speed=0.03, seed=5)
    assert torch.equal(demos["observation"], expected["observation"].reshape(60, 10))
    with pytest.raises(ValueError, match=r"horizon: file has 10, requested 12"):
        ensure_circles_demos(path, **{**config, "horizon": 12})
    with pytest.raises(ValueError, match=r"seed: file has 5, requested 6"):
        ensure_circles_demos(path, **{**config, "seed": 6})
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(DemoTruncatedError, match="delete it to regenerate"):
        ensure_circles_demos(cut, **config)
    assert len(calls) == 1

"""``infogail-demos view``: a PNG contact sheet of an episode; the documented Foxglove layout."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from infogail_trl.cli import demos as demos_cli
from infogail_trl.data import DemoWriter, ensure_circles_demos

DOCS = Path(__file__).resolve().parents[2] / "docs"


def _png(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return matplotlib.image.imread(path)


def test_view_circles_draws_the_traces(tmp_path, capsys):
    path = ensure_circles_demos(
        tmp_path / "c.mcap", episodes_per_mode=1, horizon=12, speed=0.02, seed=0
    )
    out = tmp_path / "sheet.png"
    assert demos_cli.main(["view", str(path), "--episode", "2", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {out}"
    image = _png(out)
    assert image.shape[0] > 200 and image.shape[1] > 500
    assert image[..., :3].std() > 0.05  # something was drawn
    # default output name; asking for a key that is not there is an error naming it
    assert demos_cli.main(["view", str(path)]) == 0
    assert (tmp_path / "c.episode0.png").exists()
    assert demos_cli.main(["view", str(path), "--keys", "nope"]) == 1
    assert "nope" in capsys.readouterr().err
    assert demos_cli.main(["view", str(path), "--episode", "9"]) == 1
    assert "no complete episode 9" in capsys.readouterr().err


@pytest.mark.parametrize("layout", ["CHW", "HWC"])
def test_view_camera_file_shows_the_frames(tmp_path, layout):
    n = 20
    frames = torch.zeros(n, 3, 40, 60, dtype=torch.uint8)
    frames[:, 0] = 255  # pure red frames: the sheet must contain red pixels
    if layout == "HWC":
        frames = frames.permute(0, 2, 3, 1).contiguous()
    path = tmp_path / "cam.mcap"
    with DemoWriter(path) as w:
        w.write_episode(
            TensorDict(
                pixels=frames,
                action=torch.linspace(-1, 1, n * 3).reshape(n, 3),
                aux=torch.randn(n, 10),
                batch_size=[n],
            )
        )
    out = demos_cli.view_episode(path, out=tmp_path / "cam.png", frames=4)
    rgb = _png(out)[..., :3]
    red = (rgb[..., 0] > 0.95) & (rgb[..., 1] < 0.05) & (rgb[..., 2] < 0.05)
    # 4 frames of 40x60 at dpi 90 (scaled to fit): a large red area, and not only red
    assert red.sum() > 2000 and red.mean() < 0.5


def test_foxglove_layout_names_the_file_topics():
    layout = json.loads((DOCS / "foxglove_layout.json").read_text())
    configs = layout["configById"]
    images = [c for k, c in configs.items() if k.startswith("Image!")]
    plots = [c for k, c in configs.items() if k.startswith("Plot!")]
    assert images and images[0]["imageMode"]["imageTopic"] == "/infogail/data/pixels"
    paths = {p["value"] for plot in plots for p in plot["paths"]}
    assert "/infogail/data/action.f32[0]" in paths and "/infogail/data/aux.f32[0]" in paths

"""infogail_trl.evaluation.driving: figures of driving rollouts, read back pixel by pixel."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from matplotlib import colormaps
from tensordict import TensorDict
from torchvision.io import decode_png, read_file

from infogail_trl.evaluation.driving import (
    driving_compare_figure,
    driving_trajectory_figure,
    frame_strip_figure,
    interpolated_code_figure,
    road_lines,
    scenario_road_lines,
    straight_road_lines,
    strip_frames,
    training_progress_figure,
)

MARGIN = 3.0
X0, X1 = 20.0, 270.0


def _rgb(k: int, alpha: float = 1.0) -> torch.Tensor:
    """tab10 colour ``k`` drawn with ``alpha`` on white, as 0-255 RGB."""
    colour = torch.tensor(colormaps["tab10"](k)[:3]) * 255
    return alpha * colour + (1 - alpha) * 255


def _image(path: Path) -> torch.Tensor:
    """The PNG as ``[H, W, 3]`` (alpha dropped)."""
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return decode_png(read_file(str(path)))[:3].permute(1, 2, 0).float()


def _near(img: torch.Tensor, rgb: torch.Tensor, tol: float = 20.0) -> torch.Tensor:
    return ((img - rgb).abs() <= tol).all(-1)


def _tinted(img: torch.Tensor, k: int, tol: float = 25.0) -> torch.Tensor:
    """Pixels of tab10 colour ``k`` at any opacity >= 0.3 over white (lines overlap, blend)."""
    ink, colour = 255 - img, 255 - _rgb(k)
    amount = (ink * colour).sum(-1, keepdim=True) / (colour * colour).sum()
    return ((ink - amount * colour).norm(dim=-1) <= tol) & (amount[..., 0] >= 0.3)


def _plot_box(img: torch.Tensor) -> tuple[int, int, int, int]:
    """The axes frame (black spines): first and last row and column of each panel's box."""
    dark = (img < 60).all(-1)
    h, w = dark.shape
    cols = (dark.sum(0) > 0.5 * h).nonzero().flatten()
    rows = (dark.sum(1) > 0.35 * w).nonzero().flatten()
    assert len(cols) >= 2 and len(rows) >= 2, "no axes frame found"
    return int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())


def _lane_changes(n_per: int = 3, steps: int = 60) -> dict[str, torch.Tensor]:
    """Code 0 changes to the left lane (y = 0), code 1 to the right lane (y = 8), from y = 4."""
    t = torch.linspace(0, 1, steps)
    ego = torch.zeros(2 * n_per, steps, 8)
    ego[..., 0] = X0 + (X1 - X0) * t
    shift = (t / 0.3).clamp(max=1.0)  # the change ends at x = 95
    for i in range(2 * n_per):
        ego[i, :, 1] = 4.0 + (-4.0 if i < n_per else 4.0) * shift
    ego[..., 3] = 25.0
    return {"ego": ego, "code_index": torch.tensor([0] * n_per + [1] * n_per)}


def _to_pixel(box, x: float, y: float, ylim: tuple[float, float]) -> tuple[float, float]:
    top, bottom, left, right = box
    col = left + (x - (X0 - MARGIN)) / (X1 - X0 + 2 * MARGIN) * (right - left)
    row = top + (y - ylim[0]) / (ylim[1] - ylim[0]) * (bottom - top)  # y grows downwards
    return row, col


def test_trajectory_figure_size_and_sides(tmp_path):
    traj = _lane_changes()
    out = driving_trajectory_figure(
        traj, out=tmp_path / "pass.png", road=straight_road_lines(lanes=3), panel_size=(7, 3)
    )
    img = _image(out)
    assert img.shape == (300, 700, 3)
    box = _plot_box(img)
    ylim = (0.0 - MARGIN, 8.0 + MARGIN)
    blue, orange = _tinted(img, 0), _tinted(img, 1)
    # after the lane change (x = 200): code 0 on the left lane (top), code 1 on the right lane
    for mask, y in ((blue, 0.0), (orange, 8.0)):
        row, col = _to_pixel(box, 200.0, y, ylim)
        rows = mask[:, round(col)].nonzero().flatten().float()
        assert len(rows) > 0 and (rows - row).abs().max() <= 4, (rows.tolist(), row)
    # before it (x = 22) both share the middle lane: the coloured pixels lie on y = 4
    row, col = _to_pixel(box, 22.0, 4.0, ylim)
    column = img[box[0] + 2 : box[1] - 1, round(col)]
    rows = ((column.max(-1).values - column.min(-1).values) > 60).nonzero().flatten() + box[0] + 2
    assert len(rows) > 0 and (rows.float() - row).abs().max() <= 4, (rows.tolist(), row)
    # long along x, short along y: both spread over most of the plot's width
    top, bottom, left, right = box
    assert blue[top:bottom, left:right].any(0).float().mean() > 0.8
    # no crash marker (opaque code colour) without "crashed"
    assert not _near(img[top:bottom, left:right], _rgb(0), 12).any()


def test_trajectory_figure_marks_crashes_where_they_end(tmp_path):
    traj = _lane_changes()
    traj["length"] = torch.tensor([12, 60, 60, 60, 60, 60])  # rollout 0 ends at step 11
    traj["crashed"] = torch.tensor([True, False, False, False, False, False])
    # past its end, rollout 0's rows hold the next episode (reset to x = 20 on the middle lane)
    traj["ego"][0, 12:, 0] = torch.linspace(X0, X1, 48)
    traj["ego"][0, 12:, 1] = 4.0
    img = _image(driving_trajectory_figure(traj, out=tmp_path / "crash.png"))
    top, bottom, left, right = box = _plot_box(img)
    end = traj["ego"][0, 11]  # mid lane change, y = 1.5
    row, col = _to_pixel(box, float(end[0]), float(end[1]), (0.0 - MARGIN, 8.0 + MARGIN))
    marker = _near(img[top:bottom, left:right], _rgb(0), 12).nonzero().float()
    assert len(marker) > 10
    centre = marker.mean(0) + torch.tensor([top, left])
    assert (centre - torch.tensor([row, col])).abs().max() <= 4, (centre.tolist(), row, col)
    # rows past its length are not drawn: no code 0 on the middle lane at x = 200
    row4, col4 = _to_pixel(box, 200.0, 4.0, (0.0 - MARGIN, 8.0 + MARGIN))
    assert not _tinted(img, 0)[round(row4) - 6 : round(row4) + 7, round(col4)].any()
    without = _image(driving_trajectory_figure({**traj, "length": None}, out=tmp_path / "all.png"))
    assert _tinted(without, 0)[round(row4) - 6 : round(row4) + 7, round(col4)].any()


def test_training_progress_figure_one_panel_per_stage(tmp_path):
    traj = _lane_changes()
    stages = [("BC init", traj), ("iter 50", traj), ("iter 200", traj)]
    img = _image(training_progress_figure(stages, out=tmp_path / "p.png", panel_size=(4, 3)))
    assert img.shape == (300, 1200, 3)
    for i in range(3):
        third = img[:, i * 400 : (i + 1) * 400]
        assert _tinted(third, 0).sum() > 100
        assert _tinted(third, 1).sum() > 100
    with pytest.raises(ValueError, match="at least one"):
        training_progress_figure([], out=tmp_path / "none.png")
    with pytest.raises(ValueError, match=r"stage 1 \('bad'\).*'ego'"):
        bad = {"ego": torch.zeros(2, 5, 2), "code_index": torch.tensor([0, 1])}
        training_progress_figure([("ok", traj), ("bad", bad)], out=tmp_path / "bad.png")


def test_interpolated_code_figure_colours_and_errors(tmp_path):
    traj = _lane_changes(n_per=2)
    mid = traj["ego"][:2].clone()
    mid[..., 1] = 4.0  # the code between the two keeps the middle lane
    both = {"ego": torch.cat([traj["ego"], mid]), "code_index": torch.tensor([2, 2, 0, 0, 1, 1])}
    codes = torch.tensor([[0.0, 1.0], [0.5, 0.5], [1.0, 0.0]])  # rows: e_1, soft, e_0
    img = _image(interpolated_code_figure(both, codes=codes, out=tmp_path / "i.png"))
    box = _plot_box(img)
    ylim = (0.0 - MARGIN, 8.0 + MARGIN)
    # a one-hot e_k has code k's colour wherever it sits in ``codes``; the soft code tab10 2
    for k, y in ((0, 0.0), (1, 8.0), (2, 4.0)):
        row, col = _to_pixel(box, 200.0, y, ylim)
        rows = _tinted(img, k)[:, round(col)].nonzero().flatten().float()
        assert len(rows) > 0 and (rows - row).abs().max() <= 4, (k, rows.tolist(), row)
    with pytest.raises(ValueError, match="must index the 3 rows"):
        interpolated_code_figure(
            {**both, "code_index": both["code_index"] + 1}, codes=codes, out=tmp_path / "x.png"
        )
    with pytest.raises(ValueError, match="shape \\[n_codes, dim\\]"):
        interpolated_code_figure(both, codes=torch.tensor([0.5, 0.5]), out=tmp_path / "x.png")
    with pytest.raises(ValueError, match="repeat a one-hot"):
        interpolated_code_figure(both, codes=torch.eye(2)[[0, 0, 1]], out=tmp_path / "x.png")


@pytest.mark.parametrize("layout", ["steps", "episodes"])
def test_compare_figure_expert_then_runs(tmp_path, layout):
    traj = _lane_changes(n_per=2)
    ego, steps = traj["ego"], traj["ego"].shape[1]
    mode = traj["code_index"][:, None].expand(4, steps)
    demos = TensorDict({"ego": ego, "mode": mode}, batch_size=[4, steps])
    if layout == "steps":  # as load_demos gives them
        demos.set("episode", torch.arange(4)[:, None].expand(4, steps))
        demos = demos.reshape(-1)
    swapped = {"ego": ego, "code_index": 1 - traj["code_index"]}
    out = driving_compare_figure(
        demos, [("InfoGAIL", swapped)], out=tmp_path / "c.png", panel_size=(5, 3)
    )
    img = _image(out)
    assert img.shape == (300, 1000, 3)
    expert, run = img[:, :500], img[:, 500:]
    half = _plot_box(expert)[0] + (_plot_box(expert)[1] - _plot_box(expert)[0]) // 2
    # expert by mode: mode 0 above the middle; the run's code 0 is the other side
    assert _tinted(expert[:half], 0).sum() > _tinted(expert[half:], 0).sum()
    assert _tinted(run[half:], 0).sum() > _tinted(run[:half], 0).sum()
    with pytest.raises(KeyError, match="lack \\['ego'\\]"):
        driving_compare_figure(demos.exclude("ego"), [], out=tmp_path / "x.png")
    with pytest.raises(ValueError, match="'episode' index"):
        flat = TensorDict({"ego": ego.reshape(-1, 8), "mode": mode.reshape(-1)}, [4 * steps])
        driving_compare_figure(flat, [], out=tmp_path / "x.png")


def test_trajectory_errors_name_key_and_shape(tmp_path):
    traj = _lane_changes(n_per=1)
    out = tmp_path / "x.png"
    with pytest.raises(KeyError, match="lack \\['code_index'\\]"):
        driving_trajectory_figure({"ego": traj["ego"]}, out=out)
    with pytest.raises(
        ValueError, match=r"'ego'\] must have shape \[n >= 1, T >= 1, 8\].*\(2, 60\)"
    ):
        driving_trajectory_figure({**traj, "ego": traj["ego"][..., 0]}, out=out)
    with pytest.raises(ValueError, match=r"'code_index'\] must be integers of shape \[2\]"):
        driving_trajectory_figure({**traj, "code_index": torch.tensor([0.0, 1.0])}, out=out)
    with pytest.raises(ValueError, match="'length'\\] must be <= T = 60"):
        driving_trajectory_figure({**traj, "length": torch.tensor([61, 3])}, out=out)
    with pytest.raises(ValueError, match="'crashed'\\] must have shape \\[2\\]"):
        driving_trajectory_figure({**traj, "crashed": torch.tensor([True])}, out=out)
    assert not out.exists()


def test_frame_strip_size_content_and_frame_colours(tmp_path):
    n, k, h, w, pad = 2, 3, 12, 20, 4
    frames = torch.zeros(n, k, 3, h, w, dtype=torch.uint8)
    for i in range(n):
        for j in range(k):
            frames[i, j] = 10 + 40 * i + 10 * j  # a grey level per code and time
    img = _image(frame_strip_figure(frames, out=tmp_path / "s.png", padding=pad))
    labels = img.shape[1] - (k * (w + pad) + pad)  # the labels' column, then the frames
    assert img.shape[0] == n * (h + pad) + pad and 20 < labels < 80
    for i in range(n):
        for j in range(k):
            r, c = pad + i * (h + pad), labels + pad + j * (w + pad)
            assert (img[r : r + h, c : c + w] == 10 + 40 * i + 10 * j).all(), (i, j)
        border_row = i * (h + pad) + pad + h  # just under row i: its box, in code i's colour
        assert _near(img[border_row, pad:-pad], _rgb(i), 2).all()
        label = img[r : r + h, pad : labels - 1]  # its label: written in code i's colour
        assert _near(label, _rgb(i), 60).any() and not _near(label, _rgb(1 - i), 60).any()
    with pytest.raises(ValueError, match="uint8 \\[n_codes, k, 3, H, W\\]"):
        frame_strip_figure(frames.float(), out=tmp_path / "x.png")
    with pytest.raises(ValueError, match="uint8 \\[n_codes, k, 3, H, W\\]"):
        frame_strip_figure(frames[0], out=tmp_path / "x.png")
    with pytest.raises(ValueError, match="2 codes need 2 labels, got 1"):
        frame_strip_figure(frames, out=tmp_path / "x.png", labels=["left"])


def test_strip_frames_picks_first_rollout_of_each_code_within_its_length():
    pixels = torch.arange(3 * 10, dtype=torch.uint8).view(3, 10, 1, 1, 1).expand(3, 10, 3, 4, 4)
    strip = strip_frames(pixels, torch.tensor([1, 0, 0]), k=3, length=torch.tensor([10, 5, 10]))
    assert strip.shape == (2, 3, 3, 4, 4)
    assert strip[:, :, 0, 0, 0].tolist() == [[10, 12, 14], [0, 4, 9]]
    with pytest.raises(ValueError, match="no rollout has code 1"):
        strip_frames(pixels, torch.tensor([0, 2, 2]), k=2)
    with pytest.raises(ValueError, match="length must have shape \\[3\\] with values in"):
        strip_frames(pixels, torch.tensor([0, 1, 1]), k=2, length=torch.tensor([0, 3, 3]))


def test_road_lines_from_highway_env():
    from highway_env.road.road import RoadNetwork

    lines = road_lines(RoadNetwork.straight_road_network(3, length=50.0))
    expected = straight_road_lines(lanes=3, length=50.0)
    assert [line.dashed for line in lines] == [line.dashed for line in expected]
    for got, want in zip(lines, expected, strict=True):
        torch.testing.assert_close(got.points, want.points)
    # turn: the curve's markings lie on circles about (60, -30) of radius 30 +- 2.5 and 35 + 2.5
    turn = scenario_road_lines("turn")
    curved = [line for line in turn if line.points.shape[0] > 2]
    radii = sorted(
        round(float((line.points - torch.tensor([60.0, -30.0])).norm(dim=-1).mean()), 3)
        for line in curved
    )
    assert radii == [27.5, 32.5, 37.5]
    with pytest.raises(ValueError, match="unknown scenario 'circles'"):
        scenario_road_lines("circles")

"""The tutorial notebooks run end to end (small budget) and are committed without outputs."""

from __future__ import annotations

import json
import re
from pathlib import Path

import nbformat
import pytest
import torch
from nbclient import NotebookClient
from omegaconf import DictConfig

from infogail_trl.experiment import build_networks, compose_config, trainer_config

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
CIRCLES = NOTEBOOKS / "01_circles_infogail.ipynb"
TRANSFORMS = NOTEBOOKS / "02_transforms_in_your_agent.ipynb"
# TrainerConfig fields the notebook sets from its budget, not from configs/
BUDGET_FIELDS = {
    "seed",
    "iterations",
    "frames_per_batch",
    "eval_every",
    "checkpoint_every",
    "progress_bar",
}
CONFIG_MARK = "NOTEBOOK_TRAINER_CONFIG "
NETWORKS_MARK = "NOTEBOOK_NETWORKS "
NETWORKS = ("policy", "value", "critic", "posterior")
REPORT_CELL = f"""
import dataclasses, json
print({CONFIG_MARK!r} + json.dumps(dataclasses.asdict(config)))
print({NETWORKS_MARK!r} + json.dumps({{
    name: {{"repr": repr(net), "buffers": {{k: b.tolist() for k, b in net.named_buffers()}}}}
    for name, net in zip({NETWORKS!r}, (policy, value, critic, posterior))
}}))
"""


TRANSFORMS_MARK = "NOTEBOOK_TRANSFORMS "
# reports the env's transforms (which are the package's own) and the posterior's class
TRANSFORMS_REPORT_CELL = f"""
import json
import infogail_trl.transforms
import tensordict.nn
print({TRANSFORMS_MARK!r} + json.dumps({{
    "transforms": [type(t).__name__ for t in env.transform],
    "ours": [type(t) is getattr(infogail_trl.transforms, type(t).__name__, None)
             for t in env.transform],
    "plain_posterior": type(posterior) is tensordict.nn.TensorDictModule,
}}))
"""
# iterations of the tests' run of notebook 02: posterior accuracy 0.96-0.99 on seeds 0, 1, 2
TRANSFORMS_ITERATIONS = 15


def _describe(net: torch.nn.Module) -> dict:
    """What the notebook's extra cell reports: structure (activations, sizes) and fixed buffers."""
    return {"repr": repr(net), "buffers": {k: b.tolist() for k, b in net.named_buffers()}}


def _marked(nb: nbformat.NotebookNode, mark: str) -> dict:
    line = next(ln for ln in _stream_text(nb).splitlines() if ln.startswith(mark))
    return json.loads(line[len(mark) :])


def _circles_cfg(data_root: Path) -> DictConfig:
    return compose_config("experiment=circles", f"data_root={data_root}")


def _stream_text(nb: nbformat.NotebookNode) -> str:
    return "".join(
        out.get("text", "")
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.outputs
        if out.output_type == "stream" and out.get("name") == "stdout"
    )


def _images(nb: nbformat.NotebookNode) -> int:
    return sum(
        "image/png" in out.get("data", {})
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.outputs
    )


@pytest.mark.parametrize("path", sorted(NOTEBOOKS.glob("*.ipynb")), ids=lambda p: p.name)
def test_notebook_committed_without_outputs(path: Path) -> None:
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    dirty = [
        i
        for i, cell in enumerate(nb.cells)
        if cell.cell_type == "code" and (cell.outputs or cell.execution_count is not None)
    ]
    assert not dirty, f"{path.name}: clear the outputs of cells {dirty} before committing"
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"


def _execute(
    path: Path, workdir: Path, *, env: dict[str, str], report_cell: str
) -> nbformat.NotebookNode:
    """Runs the notebook in ``workdir`` with ``env`` set, plus an extra last reporting cell."""
    mp = pytest.MonkeyPatch()
    for name, value in {**env, "MPLBACKEND": "module://matplotlib_inline.backend_inline"}.items():
        mp.setenv(name, value)
    try:
        nb = nbformat.read(path, as_version=4)
        # the extra last cell (not in the file) reports what the notebook built
        nb.cells.append(nbformat.v4.new_code_cell(report_cell))
        client = NotebookClient(
            nb,
            timeout=120,
            kernel_name="python3",
            resources={"metadata": {"path": str(workdir)}},
        )
        client.execute()  # raises CellExecutionError naming the failing cell
    finally:
        mp.undo()
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.outputs
        if out.output_type == "error"
    ]
    assert not errors
    return nb


@pytest.fixture(scope="module")
def executed_circles(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[nbformat.NotebookNode, Path]:
    """The circles tutorial executed with 3 iterations and 8 envs in a fresh working dir."""
    workdir = tmp_path_factory.mktemp("nb_circles")
    env = {
        "INFOGAIL_NB_ITERATIONS": "3",
        "INFOGAIL_NB_ENVS": "8",
        "INFOGAIL_NB_SEED": "0",
        "INFOGAIL_NB_DATA": str(workdir / "data"),
    }
    return _execute(CIRCLES, workdir, env=env, report_cell=REPORT_CELL), workdir


def test_circles_notebook_runs(executed_circles: tuple[nbformat.NotebookNode, Path]) -> None:
    nb, workdir = executed_circles
    text = _stream_text(nb)
    # the budget came from the environment
    assert "3 iterations, 8 environments, seed 0" in text
    # the spec check and the code held through each episode
    assert "code held through each episode: True" in text
    # the demos were recorded into the data dir we gave, then loaded
    assert "-> 7680 expert (s, a) pairs" in text
    assert list((workdir / "data" / "demos").glob("*.mcap"))
    # two iterations by hand, then train_iteration() up to the budget
    assert "iteration 1: batch (8, 128)" in text
    assert "iteration 2: batch (8, 128)" in text
    assert "iteration 3: 3072 frames" in text
    # the evaluation printed its metrics, with sane values
    acc = re.search(r"posterior accuracy: ([0-9.]+) \(code -> mode \[(.*?)\]\)", text)
    assert acc, text[-2000:]
    assert 0.33 <= float(acc.group(1)) <= 1.0  # best matching: never below 1/3
    assert sorted(int(m) for m in acc.group(2).split(",")) == [0, 1, 2]
    modes = re.search(r"modes reproduced: (\d) of 3", text)
    assert modes and 0 <= int(modes.group(1)) <= 3
    consistency = re.search(r"code consistency: ([0-9.]+)", text)
    assert consistency and 0.0 <= float(consistency.group(1)) <= 1.0
    # the TRPO step respected its trust region (the cell asserts it, too)
    kl = re.search(r"'kl': ([0-9.e-]+), 'surrogate_improvement'", text)
    assert kl and 0.0 < float(kl.group(1)) <= 0.01
    # the expert figure and the trajectories-by-code figure
    assert _images(nb) == 2


def test_circles_notebook_uses_the_configs_values(
    executed_circles: tuple[nbformat.NotebookNode, Path], tmp_path: Path
) -> None:
    """The tutorial's TrainerConfig is `infogail-train experiment=circles`'s, budget aside."""
    nb, _ = executed_circles
    notebook = _marked(nb, CONFIG_MARK)
    expected = trainer_config(_circles_cfg(tmp_path)).__dict__
    differ = {
        k: (notebook[k], expected[k])
        for k in expected
        if k not in BUDGET_FIELDS and notebook[k] != expected[k]
    }
    assert not differ, (
        f"notebook vs configs/ (experiment=circles), update the notebook's TrainerConfig: {differ}"
    )


def test_circles_notebook_builds_the_configs_networks(
    executed_circles: tuple[nbformat.NotebookNode, Path], tmp_path: Path
) -> None:
    """Same layers, activations and fixed std as ``build_networks`` of the circles config."""
    nb, _ = executed_circles
    notebook = _marked(nb, NETWORKS_MARK)
    nets = build_networks(_circles_cfg(tmp_path))
    for name in NETWORKS:
        assert notebook[name] == _describe(getattr(nets, name)), (
            f"notebook's {name} differs from build_networks(configs/ experiment=circles): "
            "update the notebook's network cell (configs/config.yaml, model section)"
        )


# -- 02: LatentCode and PosteriorReward in a plain torchrl PPO agent on Pendulum -----------------
@pytest.fixture(scope="module")
def executed_transforms(tmp_path_factory: pytest.TempPathFactory) -> nbformat.NotebookNode:
    """Notebook 02 executed with a small budget (15 iterations: about 20 s in all)."""
    workdir = tmp_path_factory.mktemp("nb_transforms")
    env = {"INFOGAIL_NB_ITERATIONS": str(TRANSFORMS_ITERATIONS), "INFOGAIL_NB_SEED": "0"}
    return _execute(TRANSFORMS, workdir, env=env, report_cell=TRANSFORMS_REPORT_CELL)


def test_transforms_notebook_learns_distinct_behaviours(
    executed_transforms: nbformat.NotebookNode,
) -> None:
    text = _stream_text(executed_transforms)
    assert f"{TRANSFORMS_ITERATIONS} iterations, 8 environments, seed 0" in text
    # the code is held through each episode and redrawn at resets, in a rollout and in training
    assert "code held through each episode: True | code redrawn at resets: True" in text
    assert f"iteration {TRANSFORMS_ITERATIONS}: reward" in text
    # on fresh rollouts the user's posterior names the code far above chance (1/2)...
    acc = re.search(r"posterior accuracy on fresh rollouts: ([0-9.]+) \(chance 0.50\)", text)
    assert acc, text[-2000:]
    assert float(acc.group(1)) > 0.75
    # ... and the two codes push (and spin) the pendulum in opposite directions
    per_code = re.findall(
        r"code (\d): accuracy ([0-9.]+), mean torque ([-+][0-9.]+), "
        r"mean angular velocity ([-+][0-9.]+) rad/s",
        text,
    )
    assert [int(c[0]) for c in per_code] == [0, 1], text[-2000:]
    (_, acc0, torque0, speed0), (_, acc1, torque1, speed1) = per_code
    assert min(float(acc0), float(acc1)) > 0.5
    assert float(torque0) * float(torque1) < 0 and float(speed0) * float(speed1) < 0
    assert _images(executed_transforms) == 1


def test_transforms_notebook_uses_our_transforms_and_a_plain_module(
    executed_transforms: nbformat.NotebookNode,
) -> None:
    """The notebook's env holds the package's LatentCode and PosteriorReward, not local copies,
    and its posterior is the user's own plain TensorDictModule."""
    report = _marked(executed_transforms, TRANSFORMS_MARK)
    assert report["transforms"] == [
        "LatentCode",
        "CatTensors",
        "PosteriorReward",
        "RewardAugmentation",
    ]
    assert report["ours"] == [True, False, True, True]
    assert report["plain_posterior"]


# -- 03: the visual pipeline on pass, step by step -----------------------------------------------
VISUAL = NOTEBOOKS / "03_visual_infogail_pass.ipynb"
VISUAL_MARK = "NOTEBOOK_VISUAL "
# reports what the notebook built
VISUAL_REPORT_CELL = f"""
import json
print({VISUAL_MARK!r} + json.dumps({{
    "transforms": [type(t).__name__ for t in env.transform],
    "features": list(features.shape),
    "trunk": repr(trunk),
    "kl": policy_stats["kl"],
    "max_kl": config.max_kl,
    "iterations": trainer.iteration,
    "frames": trainer.frames,
    "metrics": {{k: v for k, v in metrics.items() if isinstance(v, (int, float, list))}},
}}))
"""
# 2 iterations of 2 envs x 100 steps, 2 demonstrations per mode, 2 evaluation rollouts per code
VISUAL_BUDGET = {
    "INFOGAIL_NB_ITERATIONS": "2",
    "INFOGAIL_NB_ENVS": "2",
    "INFOGAIL_NB_DEMOS": "2",
    "INFOGAIL_NB_EVAL": "2",
    "INFOGAIL_NB_SEED": "0",
}


def _quick_pass_trunk(data_root: Path) -> tuple[tuple[int, int, int], torch.nn.Module]:
    """Frame shape and frozen trunk (``ResNetFeatures``) of the task of ``infogail-train
    experiment=pass profile=quick`` (what notebook 03 builds)."""
    from infogail_trl.cli.reproduce import compose_run_config
    from infogail_trl.experiment import build_task

    task = build_task(
        compose_run_config("pass", "infogail", profile="quick", seed=0, data_root=data_root)
    )
    return task.frame_shape, task.features_transform()


@pytest.fixture(scope="module")
def executed_visual(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[nbformat.NotebookNode, Path]:
    """Notebook 03 executed at a tiny budget in a fresh working dir (its data root too)."""
    workdir = tmp_path_factory.mktemp("nb_visual")
    env = {**VISUAL_BUDGET, "INFOGAIL_NB_DATA": str(workdir)}
    return _execute(VISUAL, workdir, env=env, report_cell=VISUAL_REPORT_CELL), workdir


def test_visual_notebook_runs(executed_visual: tuple[nbformat.NotebookNode, Path]) -> None:
    nb, workdir = executed_visual
    text = _stream_text(nb)
    report = _marked(nb, VISUAL_MARK)
    # the budget came from the environment
    assert (
        "2 iterations, 2 environments, 2 demonstrations per mode, 2 evaluation rollouts per "
        "code, seed 0"
    ) in text
    # both envs passed check_env_specs (which raises otherwise); the task env's transforms
    assert "check_env_specs (driving env): ok" in text
    assert "check_env_specs (task env): ok" in text
    assert report["transforms"] == ["FrameResize", "ResNetFeatures", "LatentCode"]
    # the demos were recorded under the data root, their features cached next to them
    demo = workdir / "data" / "demos" / "pass_e2_h100_s0.mcap"
    assert demo.is_file()
    assert len(list(Path(f"{demo}.features").iterdir())) == 1
    assert "400 expert steps" in text
    # 30 % held out by demonstration: 1 of the 2 of each mode
    assert "train: 200 pairs, demonstrations per mode [1, 1]" in text
    assert "held-out: 200 pairs, demonstrations per mode [1, 1]" in text
    # one iteration by hand, then train_iteration() up to the budget
    assert "iteration 1: batch (2, 100)" in text
    assert "iteration 2: 400 frames" in text
    assert (report["iterations"], report["frames"]) == (2, 400)
    # the two frames, the expert vs the policy by code, the strip of frames per code
    assert _images(nb) == 3
    assert (workdir / "outputs" / "03_visual_infogail_pass" / "compare.png").is_file()


def test_visual_notebook_features_are_the_trunks(
    executed_visual: tuple[nbformat.NotebookNode, Path], tmp_path: Path
) -> None:
    """The features the notebook shows are what the quick profile's trunk gives its frames."""
    from infogail_trl.transforms import ResNetFeatures

    nb, _ = executed_visual
    text = _stream_text(nb)
    frame_shape, trunk = _quick_pass_trunk(tmp_path)
    # env.features of the quick profile: resnet18 cut after layer1, seeded random weights
    assert repr(trunk) == repr(
        ResNetFeatures(arch="resnet18", layer="layer1", weights=None, seed=0)
    )
    expected = tuple(trunk.feature_shape(frame_shape))
    assert frame_shape == (3, 32, 64) and expected == (64, 8, 16)
    assert f"features of one frame: {expected} torch.float32" in text
    assert _marked(nb, VISUAL_MARK)["features"] == list(expected)
    assert _marked(nb, VISUAL_MARK)["trunk"] == repr(trunk)
    # in the env: a 5-step rollout of 2 envs
    assert f"'features': torch.float32, {(2, 5, *expected)}" in text
    assert "cpu profile's trunk on a 110x200 frame: (128, 7, 13)" in text


def test_visual_notebook_trpo_steps_stay_in_the_trust_region(
    executed_visual: tuple[nbformat.NotebookNode, Path],
) -> None:
    nb, _ = executed_visual
    text = _stream_text(nb)
    report = _marked(nb, VISUAL_MARK)
    by_hand = re.search(
        r"iteration 1: batch \(2, 100\), TRPO KL ([0-9.e-]+) \(max_kl ([0-9.]+)\)", text
    )
    assert by_hand, text[-2000:]
    kl, max_kl = float(by_hand.group(1)), float(by_hand.group(2))
    assert max_kl == report["max_kl"] == 0.01  # configs/policy_opt/trpo.yaml
    assert 0.0 < kl <= max_kl and kl == pytest.approx(report["kl"], abs=1e-5)
    later = re.search(r"iteration 2: 400 frames, reward [-0-9.]+, TRPO KL ([0-9.e-]+)", text)
    assert later and 0.0 < float(later.group(1)) <= max_kl


def test_visual_notebook_metrics_are_in_their_ranges(
    executed_visual: tuple[nbformat.NotebookNode, Path],
) -> None:
    nb, _ = executed_visual
    text = _stream_text(nb)
    metrics = _marked(nb, VISUAL_MARK)["metrics"]
    acc = re.search(
        r"posterior accuracy on held-out pairs: ([0-9.]+) \(code -> mode \[(.*?)\], chance 0.50\)",
        text,
    )
    assert acc, text[-2000:]
    # best matching of 2 codes to 2 modes of equally many pairs: never below 1/2
    assert 0.5 <= float(acc.group(1)) <= 1.0
    assert float(acc.group(1)) == pytest.approx(metrics["posterior_accuracy"], abs=5e-4)
    assert sorted(int(m) for m in acc.group(2).split(",")) == [0, 1]
    modes = re.search(r"modes reproduced: (\d) of 2", text)
    assert modes and 0 <= int(modes.group(1)) <= 2
    for name in ("code consistency", "crash rate"):
        value = re.search(rf"{name}: ([0-9.]+)", text)
        assert value and 0.0 <= float(value.group(1)) <= 1.0, name
    # 2 rollouts of each of the 2 codes, each followed mode 0, 1 or none (-1)
    assert (metrics["num_codes"], metrics["episodes_per_code"]) == (2, 2)
    assert len(metrics["trajectory_mode"]) == 4
    assert set(metrics["trajectory_mode"]) <= {-1, 0, 1}

"""The tutorial notebooks run end to end (small budget) and are committed without outputs."""

from __future__ import annotations

import re
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
CIRCLES = NOTEBOOKS / "01_circles_infogail.ipynb"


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


@pytest.fixture(scope="module")
def executed_circles(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[nbformat.NotebookNode, Path]:
    """The circles tutorial executed with 3 iterations and 8 envs in a fresh working dir."""
    workdir = tmp_path_factory.mktemp("nb_circles")
    mp = pytest.MonkeyPatch()
    mp.setenv("INFOGAIL_NB_ITERATIONS", "3")
    mp.setenv("INFOGAIL_NB_ENVS", "8")
    mp.setenv("INFOGAIL_NB_SEED", "0")
    mp.setenv("INFOGAIL_NB_DATA", str(workdir / "data"))
    mp.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    try:
        nb = nbformat.read(CIRCLES, as_version=4)
        client = NotebookClient(
            nb,
            timeout=120,
            kernel_name="python3",
            resources={"metadata": {"path": str(workdir)}},
        )
        client.execute()  # raises CellExecutionError naming the failing cell
    finally:
        mp.undo()
    return nb, workdir


def test_circles_notebook_runs(executed_circles: tuple[nbformat.NotebookNode, Path]) -> None:
    nb, workdir = executed_circles
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.outputs
        if out.output_type == "error"
    ]
    assert not errors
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

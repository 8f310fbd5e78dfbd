"""infogail-reproduce processes share runs: a run another process trains is never trained twice.

The other process is a real one holding the run folder's ``training.lock``; the training here is
replaced by one that writes a complete ``metrics.json`` (the sharing, not the training, is under
test).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading

import pytest

from infogail_trl.cli import reproduce
from infogail_trl.reproduce import training

HOLDER = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    from filelock import FileLock
    run_dir, seconds, finish = Path(sys.argv[1]), float(sys.argv[2]), sys.argv[3] == "finish"
    lock = FileLock(run_dir / "training.lock", timeout=0)
    lock.acquire()
    print("held", flush=True)
    time.sleep(seconds)
    if finish:
        (run_dir / "metrics.json").write_text(json.dumps({"iterations": 0, "by": "holder"}))
    lock.release()
    """
)


@pytest.fixture
def bc_run(tmp_path):
    """One planned quick BC run of pass (nothing trained: its folder does not exist yet)."""
    (run,) = reproduce.plan_runs(
        profile="quick", tasks=["pass"], seeds=[3], out=tmp_path, data_root=tmp_path, algos=["bc"]
    )
    return run


@pytest.fixture
def trainings(monkeypatch):
    """Replace the training by one that writes complete metrics; returns the calls made."""
    calls = []

    def train(cfg, run_dir):
        calls.append(run_dir)
        metrics = {"iterations": 0, "by": "this process"}
        (run_dir / "metrics.json").write_text(json.dumps(metrics))
        return metrics

    monkeypatch.setattr(training, "run_training", train)
    monkeypatch.setattr(training, "_WAIT_S", 0.05)
    return calls


def _hold(run, *, seconds: float, finish: bool = False) -> subprocess.Popen:
    """Another process holding ``run``'s lock for ``seconds`` (then finishing it, or not)."""
    run.run_dir.mkdir(parents=True, exist_ok=True)
    args = [str(run.run_dir), str(seconds), "finish" if finish else "leave"]
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, *args], stdout=subprocess.PIPE, text=True
    )
    assert holder.stdout.readline().strip() == "held"
    return holder


def test_train_only_leaves_a_held_run_to_its_holder(bc_run, trainings, capsys):
    holder = _hold(bc_run, seconds=60)
    try:
        assert reproduce.train_runs([bc_run], wait=False) == set()
        assert trainings == [] and not bc_run.complete()
        assert "another process is training it" in capsys.readouterr().err
        with pytest.raises(reproduce.RunHeldElsewhere, match="training.lock"):
            reproduce.ensure_run(bc_run)
    finally:
        holder.kill()  # SIGKILL: the OS lets the lock go with the process
        holder.wait()
    assert reproduce.train_runs([bc_run], wait=False) == {bc_run.name}
    assert trainings == [bc_run.run_dir] and bc_run.complete()


def test_a_run_finished_elsewhere_is_waited_for_and_not_retrained(bc_run, trainings):
    holder = _hold(bc_run, seconds=1.0, finish=True)
    assert reproduce.train_runs([bc_run], wait=True) == set()
    assert holder.wait(timeout=30) == 0
    assert trainings == []
    assert json.loads((bc_run.run_dir / "metrics.json").read_text())["by"] == "holder"


def test_a_run_left_unfinished_elsewhere_is_taken_over(bc_run, trainings, monkeypatch):
    holder = _hold(bc_run, seconds=60)
    killer = threading.Timer(1.0, holder.kill)  # the holder crashes mid-training
    killer.start()
    try:
        assert reproduce.train_runs([bc_run], wait=True) == {bc_run.name}
    finally:
        killer.cancel()
        holder.kill()
        holder.wait()
    assert trainings == [bc_run.run_dir]
    assert json.loads((bc_run.run_dir / "metrics.json").read_text())["by"] == "this process"


def test_force_clears_the_folder_but_not_a_holders_lock(bc_run, trainings):
    reproduce.train_runs([bc_run])
    stale = bc_run.run_dir / "stale.txt"
    stale.write_text("from an earlier training")
    assert reproduce.train_runs([bc_run]) == set()  # complete: skipped
    assert reproduce.train_runs([bc_run], force=True) == {bc_run.name}
    assert not stale.exists() and (bc_run.run_dir / "training.lock").exists()
    holder = _hold(bc_run, seconds=60)
    try:  # --force never deletes what another process is training
        with pytest.raises(reproduce.RunHeldElsewhere):
            reproduce.ensure_run(bc_run, force=True)
        assert (bc_run.run_dir / "metrics.json").is_file()
    finally:
        holder.kill()
        holder.wait()
    assert len(trainings) == 2

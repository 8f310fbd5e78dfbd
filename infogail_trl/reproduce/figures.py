"""The figures of the results page drawn from the run folders (redrawn only when stale)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from infogail_trl.reproduce.plan import PlannedRun


# ------------------------------------------------------------------------------ figures
def interpolated_figure(run: PlannedRun, out: Path, *, force: bool) -> Path | None:
    """Rollouts of the one-hot codes and of the midpoint of codes 0 and 1 (``[0.5, 0.5]``)."""
    from infogail_trl.evaluation import interpolated_code_figure, rollout_codes
    from infogail_trl.experiment import build_task, load_run

    if str(run.config.latent.get("prior", "categorical")) != "categorical":
        return None
    dim = int(run.config.latent.dim)
    if dim < 2:
        return None
    codes = torch.cat([torch.eye(dim), (torch.eye(dim)[:1] + torch.eye(dim)[1:2]) / 2])
    cache = run.run_dir / "interpolated_trajectories.pt"
    if not (cache.is_file() or (run.run_dir / "checkpoint.pt").is_file()):
        return out if out.is_file() else None  # a checkout: the committed figure, if any
    if not is_stale(cache, [run.run_dir / "checkpoint.pt"], force=force):
        if not is_stale(out, [cache]):
            return out
        trajectories = torch.load(cache, weights_only=False)
    else:
        loaded = load_run(run.run_dir)
        rollout = rollout_codes(
            loaded.policy,
            loaded.env_factory_for(loaded.latent),
            loaded.latent,
            codes=codes,
            episodes_per_code=int(run.config.eval.episodes_per_code),
            steps=loaded.task.horizon,
            seed=run.seed,
            deterministic=bool(run.config.eval.get("deterministic", False)),
        )
        trajectories = {k: v for k, v in loaded.task.trajectories(rollout).items() if k != "frames"}
        torch.save(trajectories, cache)
    return interpolated_code_figure(
        trajectories,
        codes=codes,
        out=out,
        title=f"InfoGAIL seed {run.seed}: codes one-hot and [0.5, 0.5]",
        **build_task(run.config).figure_options(),
    )


def progress_figure(run: PlannedRun, out: Path, *, force: bool) -> Path | None:
    from infogail_trl.evaluation import training_progress_figure
    from infogail_trl.experiment import build_task

    if len(run.stages) < 2:
        return None
    sources = [run.run_dir / "progress" / f"iter_{k}.pt" for k in run.stages]
    if not all(source.is_file() for source in sources):
        return out if out.is_file() else None  # a checkout: the committed figure, if any
    if not is_stale(out, sources, force=force):
        return out
    stages = [
        (
            "BC init" if k == 0 else f"iteration {k}",
            torch.load(run.run_dir / "progress" / f"iter_{k}.pt", weights_only=False),
        )
        for k in run.stages
    ]
    options = build_task(run.config).figure_options()
    options["panel_size"] = (5.0, options["panel_size"][1])
    return training_progress_figure(stages, out=out, **options)


def is_stale(target: Path, sources: Sequence[Path], *, force: bool = False) -> bool:
    """Whether ``target`` must be (re)drawn: absent, older than one of ``sources``, or
    ``force``. Absent sources do not count: a checkout has the committed figures but not the
    ``.pt`` files they were drawn from."""
    if force or not target.is_file():
        return True
    made = target.stat().st_mtime_ns
    return any(source.is_file() and source.stat().st_mtime_ns > made for source in sources)

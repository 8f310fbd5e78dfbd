"""The tables of the results page: Table 1 (cached fits), the behaviour of the codes, per
code and per stage, the targets, the settings, Table 2's expert row (cached) and the wall times."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from infogail_trl.data.digest import demo_content_sha256
from infogail_trl.reproduce.log import log_progress
from infogail_trl.reproduce.plan import PlannedRun, ReproduceError, read_json, write_json
from infogail_trl.reproduce.training import MANIFEST

__all__ = [
    "BEHAVIOUR_COLUMNS",
    "TABLE1_OPTIONS",
    "behaviour_markdown",
    "expert_row",
    "mean_sd",
    "table1",
]

#: Keywords of Table 1's fits per profile (``mode_classifier_table``'s ``options``): the quick
#: profile's (tests, a few hundred pairs) fit smaller versions of every method; the others use
#: the methods' defaults.
TABLE1_OPTIONS: dict[str, dict[str, dict[str, Any]]] = {
    "quick": {
        "kmeans": {"n_init": 1},
        "pca": {"n_init": 1},
        "svm": {"components": 20},
        "cnn": {"epochs": 3},
    },
}
_TABLE1_ORDER = ("chance", "kmeans", "pca", "infogail", "svm", "cnn")
LABELS = {
    "infogail": "InfoGAIL",
    "gail": "GAIL",
    "bc": "BC",
    "no_wgan": "InfoGAIL\\WGAN",
    "no_ra": "InfoGAIL\\RA",
    "no_rb": "InfoGAIL\\RB",
}


# ------------------------------------------------------------------------------ tables
def mean_sd(values: Sequence[float | None], *, digits: int = 3) -> str:
    """``"mean ± sd"`` (sample sd) of the numbers among ``values``; one: the number; none:
    ``"n/a"``.

    Example:
        >>> mean_sd([0.9, 0.8]), mean_sd([2, None]), mean_sd([None], digits=1)
        ('0.850 ± 0.071', '2.000', 'n/a')
    """
    present = [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
    if not present:
        return "n/a"
    text = f"{np.mean(present):.{digits}f}"
    if len(present) > 1:
        text += f" ± {np.std(present, ddof=1):.{digits}f}"
    return text


def _file_key(path: Path) -> dict[str, Any]:
    """What identifies a file's version: its name, size and SHA-256 (not its path or
    modification time, so a fresh checkout or a copy of the output folder keeps its caches)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            digest.update(chunk)
    return {"name": path.name, "bytes": path.stat().st_size, "sha256": digest.hexdigest()}


def table1(
    runs: Sequence[PlannedRun],
    *,
    cache_dir: Path,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    force: bool = False,
) -> list[dict[str, Any]]:
    """Table 1 of one task, one :func:`~infogail_trl.evaluation.mode_classifier_table` per
    InfoGAIL run of ``runs``: its seed's column.

    All columns use the task's held-out split of the training (``env.demos.heldout_share``,
    ``split_seed``: the same for every run seed); the baselines (K-means, PCA, SVM, CNN) are
    fitted on its train split with the run's seed, the InfoGAIL row is the run's posterior Q.
    Both are cached in ``cache_dir/<task>_seed<s>.json``, reused while the demonstration file
    (by content), split, seed and ``options`` (and, for Q, the checkpoint) are the same, unless
    ``force``. A run folder without its ``checkpoint.pt`` (a checkout: checkpoints are not
    committed) reuses its cached Q row if the rest of the key matches.
    """
    from infogail_trl.evaluation import METHODS, mode_classifier_table
    from infogail_trl.experiment import build_task, load_expert_demos, load_run

    infogail = [r for r in runs if r.algo == "infogail"]
    if not infogail:
        return []
    cfg = infogail[0].config
    task = build_task(cfg)
    demo_path = task.demo_path(data_root=cfg.get("data_root"))
    split: list[Any] = []

    def demos() -> tuple[Any, Any]:
        if not split:
            split.extend(task.split_demos(load_expert_demos(cfg, task=task)))
        return split[0], split[1]

    tables = []
    # the demonstrations by content (a metadata-only change of the recorder keeps the caches),
    # hashed once per task, not once per seed
    demo_key = {"name": demo_path.name, "messages_sha256": demo_content_sha256(demo_path)}
    for run in infogail:
        key = {
            "demos": demo_key,
            "heldout_share": task.heldout_share,
            "split_seed": int(cfg.env.demos.get("split_seed", 0)),
            "methods": list(METHODS),
            "options": json.loads(json.dumps(dict(options or {}))),
            "seed": run.seed,
        }
        checkpoint = run.run_dir / "checkpoint.pt"
        path = cache_dir / f"{run.task}_seed{run.seed}.json"
        cached = {} if force else (read_json(path) or {})
        changed = False
        if cached.get("key") != key:
            changed = True
            log_progress(f"{run.task}: Table 1 baselines, seed {run.seed}")
            train, heldout = demos()
            cached = {
                "key": key,
                "table": mode_classifier_table(
                    train, heldout=heldout, methods=METHODS, seed=run.seed, options=options
                ),
            }
        q_cached = cached.get("infogail") or {}
        if not checkpoint.is_file():
            same = {k: v for k, v in q_cached.get("key", {}).items() if k != "checkpoint"} == key
            if not same:
                raise ReproduceError(
                    f"{checkpoint} is absent and {path} holds no InfoGAIL Q row for this run "
                    "(demos, split, seed, options): Table 1's Q row needs the checkpoint; "
                    "retrain the run (--force)"
                )
            log_progress(
                f"{run.task} seed {run.seed}: no checkpoint.pt, the Q row of Table 1 is cached"
            )
        q_key = {**key, "checkpoint": _file_key(checkpoint)} if checkpoint.is_file() else None
        if q_key is not None and q_cached.get("key") != q_key:
            changed = True
            train, heldout = demos()
            q = mode_classifier_table(
                train,
                heldout=heldout,
                posterior=load_run(run.run_dir).posterior,
                methods=(),
                seed=run.seed,
            )
            cached["infogail"] = {"key": q_key, "row": q["rows"]["infogail"]}
        if changed:
            write_json(path, cached)
        baselines = cached["table"]
        rows = {**baselines["rows"], "infogail": cached["infogail"]["row"]}
        tables.append({**baselines, "rows": {n: rows[n] for n in _TABLE1_ORDER if n in rows}})
    return tables


#: Columns of the behaviour table: (metrics.json key, header).
BEHAVIOUR_COLUMNS = (
    ("posterior_accuracy", "posterior accuracy (Q, held-out)"),
    ("modes_reproduced", "modes reproduced"),
    ("code_consistency", "code consistency"),
    ("crash_rate", "crash / off-road rate"),
    ("mean_distance", "mean distance [m]"),
    ("train_wall_time_s", "train wall time [s]"),
)


def behaviour_markdown(metrics: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """One row per algorithm (``{algo: [metrics.json of each seed]}``), mean ± sd over seeds.

    Example:
        >>> m = {"bc": [{"modes_reproduced": 0, "crash_rate": 0.5},
        ...             {"modes_reproduced": 1, "crash_rate": 0.25}]}
        >>> print(behaviour_markdown(m).splitlines()[2])
        | BC | 2 | n/a | 0.50 ± 0.71 | n/a | 0.375 ± 0.177 | n/a | n/a |
    """
    header = ["method", "seeds", *(h for _, h in BEHAVIOUR_COLUMNS)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    digits = {"modes_reproduced": 2, "mean_distance": 1, "train_wall_time_s": 0}
    for algo, runs in metrics.items():
        cells = [LABELS.get(algo, algo), str(len(runs))]
        cells += [
            mean_sd([m.get(key) for m in runs], digits=digits.get(key, 3))
            for key, _ in BEHAVIOUR_COLUMNS
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_code_markdown(runs: Sequence[PlannedRun]) -> str:
    """Per run and code: the mode it was matched to, its share, and its rollouts by mode."""
    lines = []
    for run in runs:
        m = run.metrics or {}
        names = list(m.get("mode_names") or [])
        if not lines:
            header = ["run", "code", "matched mode", "share", *names, "none (crash, no mode)"]
            lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        counts = m.get("code_counts") or []
        per_code = int(m.get("episodes_per_code", 0))
        for code, row in enumerate(counts):
            mode = (m.get("code_to_mode") or [])[code]
            share = (m.get("code_share") or [])[code]
            cells = [
                f"{LABELS[run.algo]} seed {run.seed}",
                str(code),
                names[mode] if 0 <= mode < len(names) else "-",
                "n/a" if share is None else f"{share:.2f}",
                *(str(c) for c in row),
                str(per_code - sum(row)),
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def progress_markdown(run: PlannedRun) -> str:
    header = ["iteration", "posterior accuracy", "modes reproduced", "code consistency"]
    header += ["crash / off-road rate", "mean distance [m]", "stage train time [s]"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for k in run.stages:
        m = read_json(run.run_dir / "progress" / f"iter_{k}.json") or {}
        cells = [("0 (BC init)" if k == 0 else str(k))]
        for key, digits in (
            ("posterior_accuracy", 3),
            ("modes_reproduced", 0),
            ("code_consistency", 2),
            ("crash_rate", 2),
            ("mean_distance", 1),
            ("train_wall_time_s", 0),
        ):
            cells.append(mean_sd([m.get(key)], digits=digits))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ settings, targets
def _trunk_text(cfg: DictConfig) -> str:
    from infogail_trl.experiment import build_task

    trunk = build_task(cfg).features_transform()
    if trunk is None:
        return "none (the policy reads the frame `pixels`)"
    resize = (
        "" if trunk.resize is None else f", frames resized to {trunk.resize[0]}x{trunk.resize[1]}"
    )
    return f"{trunk.arch} cut at {trunk.layer}{resize}, weights **{trunk.weights_source}**"


def _settings_rows(cfg: DictConfig) -> list[tuple[str, str]]:
    """(setting, value) of one run's config, as the page's settings table lists them."""
    return [
        ("trunk (env.features)", _trunk_text(cfg)),
        ("frame (env.frame)", f"{cfg.env.frame.height}x{cfg.env.frame.width}"),
        ("demonstrations per mode", str(cfg.env.demos.episodes_per_mode)),
        (
            "held-out split",
            f"heldout_share {OmegaConf.select(cfg, 'env.demos.heldout_share', default=0.0)}, "
            f"split_seed {OmegaConf.select(cfg, 'env.demos.split_seed', default=0)}",
        ),
        ("iterations (InfoGAIL, GAIL)", str(cfg.trainer.iterations)),
        ("envs per iteration", str(cfg.env.n_envs)),
        ("BC", f"{cfg.trainer.bc_epochs} epochs of {cfg.trainer.bc_batch_size} pairs"),
        ("evaluation rollouts per code", str(cfg.eval.episodes_per_code)),
        ("device / threads", f"{cfg.get('device', 'auto')} / {cfg.get('threads', 1)}"),
    ]


def settings_markdown(configs: Mapping[str, DictConfig]) -> str:
    """The settings table of the page: one column per task (``configs``: task -> a run's config)."""
    columns = [_settings_rows(cfg) for cfg in configs.values()]
    lines = ["| setting | " + " | ".join(configs) + " |", "|---|" + "---|" * len(configs)]
    for i, (label, _) in enumerate(columns[0]):
        lines.append(f"| {label} | " + " | ".join(column[i][1] for column in columns) + " |")
    return "\n".join(lines)


def targets_markdown(tables: Sequence[Mapping[str, Any]], by_algo: Mapping[str, list]) -> str:
    """Issue 9's targets, checked on the measured numbers."""

    def mean(name: str) -> float | None:
        values = [t["rows"][name]["accuracy"] for t in tables if name in t["rows"]]
        return float(np.mean(values)) if values else None

    q, cnn = mean("infogail"), mean("cnn")
    unsup = [v for v in (mean("kmeans"), mean("pca")) if v is not None]
    info, bc = by_algo.get("infogail", []), by_algo.get("bc", [])
    lines = ["| target | measured | met |", "|---|---|---|"]

    def row(text: str, measured: str, ok: bool) -> None:
        lines.append(f"| {text} | {measured} | {'yes' if ok else 'no'} |")

    if q is not None and unsup:
        row(
            "Q above every unsupervised baseline (Table 1 means)",
            f"{q:.3f} vs {max(unsup):.3f}",
            q > max(unsup),
        )
    if q is not None and cnn:
        row("Q >= 0.95 x CNN (Table 1 means)", f"{q / cnn:.3f} x CNN", q / cnn >= 0.95)
    if info:
        modes = [m.get("modes_reproduced") for m in info]
        wanted = int(info[0].get("num_modes", 2))
        row(
            f"InfoGAIL reproduces all {wanted} modes (each seed)",
            ", ".join(str(v) for v in modes),
            all(v == wanted for v in modes),
        )
        consistency = [float(m.get("code_consistency", 0.0)) for m in info]
        row(
            "code consistency >= 0.9 (each seed)",
            ", ".join(f"{v:.2f}" for v in consistency),
            min(consistency) >= 0.9,
        )
    if info and bc:
        crash_info = float(np.mean([m.get("crash_rate", 1.0) for m in info]))
        crash_bc = float(np.mean([m.get("crash_rate", 1.0) for m in bc]))
        row(
            "InfoGAIL crash rate <= BC's (means)",
            f"{crash_info:.2f} vs {crash_bc:.2f}",
            crash_info <= crash_bc,
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------ Table 2
def expert_row(
    runs: Sequence[PlannedRun], *, cache_dir: Path, force: bool = False
) -> list[dict[str, Any]]:
    """Table 2's expert row: per seed of ``runs``, the scripted expert
    (:func:`~infogail_trl.experts.driving.expert_rollouts`) on the held-out scenarios the runs
    of that seed are evaluated on (``eval.episodes_per_code`` envs seeded from ``seed +
    eval.seed_offset``), as metrics like a run's (``distances``, ``mean_distance``, ...).
    Cached in ``cache_dir/expert_seed<s>.json`` while the scenario, expert and seeds are the
    same, unless ``force``. The frames are not needed: they are rendered at 16x16.
    """
    from infogail_trl.evaluation import distance_metrics
    from infogail_trl.experiment import build_task
    from infogail_trl.experts.driving import expert_rollouts

    rows = []
    for seed in sorted({r.seed for r in runs}):
        cfg = next(r.config for r in runs if r.seed == seed)
        task = build_task(cfg)
        first = int(cfg.seed) + int(OmegaConf.select(cfg, "eval.seed_offset", default=0))
        env_seeds = [first + i for i in range(int(cfg.eval.episodes_per_code))]
        gym_config = {**task.gym_config(), "observation": {"width": 16, "height": 16}}
        section = OmegaConf.select(cfg, "env.expert", default=None)
        params = {} if section is None else OmegaConf.to_container(section, resolve=True)
        key = {
            "scenario": task.scenario,
            "gym_config": json.loads(json.dumps(gym_config)),
            "expert": params,
            "env_seeds": env_seeds,
            "seed": seed,
        }
        path = cache_dir / f"expert_seed{seed}.json"
        cached = None if force else read_json(path)
        if cached is None or cached.get("key") != key:
            log_progress(
                f"{task.scenario}: the expert on {len(env_seeds)} held-out scenarios, seed {seed}"
            )
            episodes = expert_rollouts(
                task.scenario, env_seeds=env_seeds, seed=seed, env_config=gym_config, params=params
            )
            distances = [round(e.distance, 2) for e in episodes]
            crashed = [e.crashed or e.offroad for e in episodes]
            cached = {
                "key": key,
                "metrics": {
                    **distance_metrics(distances, crashed),
                    "distances": distances,
                    "steps": [e.steps for e in episodes],
                },
            }
            write_json(path, cached)
        rows.append(cached["metrics"])
    return rows


def table2_settings(cfg: DictConfig) -> str:
    t = cfg.trainer
    rows = [
        ("envs (trajectories) per iteration", str(cfg.env.n_envs)),
        ("iterations (adversarial rows)", str(t.iterations)),
        ("episode horizon (steps at 10 Hz)", str(cfg.env.horizon)),
        ("demonstrations", f"{cfg.env.demos.episodes_per_mode} x {cfg.env.horizon} steps"),
        (
            "reward (adversarial rows)",
            f"{t.critic_reward_offset} per step alive + {t.critic_reward_scale} x r(D) "
            f"+ lambda0 x speed along the lane / 30 m/s (lambda0 = {t.lambda_env}; \\RA, GAIL: 0)",
        ),
        ("critic (\\WGAN, GAIL: the GAN objective)", f"{t.critic_loss}, lr {t.critic_lr}"),
        ("replay buffer (\\RB, GAIL: none)", f"{t.replay_buffer_size} frames"),
        ("critic steps per iteration", f"{t.critic_steps} (+{t.critic_warmup_steps} early)"),
        ("BC (every row's initialisation)", f"{t.bc_epochs} epochs of {t.bc_batch_size} pairs"),
        (
            "evaluation",
            f"{cfg.eval.episodes_per_code} episodes per run, env seeds seed + "
            f"{OmegaConf.select(cfg, 'eval.seed_offset', default=0)} + i (held out), sampled "
            "actions",
        ),
        ("trunk (env.features)", _trunk_text(cfg)),
    ]
    return "\n".join(["| setting | value |", "|---|---|", *[f"| {k} | {v} |" for k, v in rows]])


def wall_markdown(runs: Sequence[PlannedRun], trained: set[str]) -> str:
    lines = [
        "| run | train wall time [s] (metrics.json) | training + evaluations [s] | this call |",
        "|---|---|---|---|",
    ]
    total_train = total_wall = 0.0
    for run in runs:
        m = run.metrics or {}
        t = float(m.get("train_wall_time_s", 0.0))
        timing = read_json(run.run_dir / MANIFEST)
        w = float(timing["wall_s"]) if timing else None
        total_train += t
        total_wall += w or 0.0
        lines.append(
            f"| {run.name} | {t:.0f} | {'-' if w is None else f'{w:.0f}'} | "
            f"{'trained' if run.name in trained else 'skipped (complete)'} |"
        )
    lines.append(f"| **total** | **{total_train:.0f}** | **{total_wall:.0f}** | |")
    return "\n".join(lines)

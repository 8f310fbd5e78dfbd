"""Which frozen trunk weights without ImageNet? SimCLR on driving frames, random init, pixels.

Where torchvision's ImageNet weights cannot be downloaded, the policy's ResNet trunk is either
randomly initialised or pre-trained on the unlabeled demonstration frames with SimCLR
(``infogail_trl.transforms.trunk_pretraining``). This measures, for each candidate trunk cut on
the half-size frame, how much of what the policy needs its frozen features carry, on held-out
demonstrations (70/30 split by demonstration, per mode, as Table 1):

- ``mode acc``: a linear probe of the mode (scikit-learn ``LogisticRegression`` on the
  flattened feature map, each channel standardised, ``C`` chosen by 3-fold cross-validation
  grouped by demonstration on the train split); ``pooled``: the same on the average-pooled map;
- ``R2 ridge`` / ``R2 5-NN``: the expert's action (acceleration and steering apart) predicted
  from the same standardised features by ridge regression (``RidgeCV``, grouped CV) and by the
  5 nearest neighbours, as the held-out R2 (1 = exact, 0 = no better than the mean action);
  ``R2 ridge ego y`` / ``lead dx``: the same ridge for what the frame shows of the state (the
  ego's lateral position, the longitudinal gap to the lead car; ``ego``, evaluation-only).

Rows: ``random`` (``ResNetFeatures(weights=None, seed=0)``); ``random+bn`` (the same weights,
BatchNorm statistics measured on 1024 frames: what fitting the statistics alone gives);
``simclr`` (a trunk pre-trained once up to the deepest layer asked, from the same random init, by
the module's CLI on all frames of the files: labels are never read; its earlier cuts are
evaluated too); ``pixels 50x50`` (the raw ``pixels_small``).
Frames are subsampled every ``--stride`` steps of each demonstration (neighbouring frames are
nearly equal); the pre-training uses every frame. Needs scikit-learn.

    .venv/bin/python bench/trunk_weights.py --demos data/demos/pass_e40_h100_s0.mcap \\
        --workdir /tmp/trunks --max-steps 60 --seeds 0 1 2 --out trunk_weights.json
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from infogail_trl._atomic import atomic_write
from infogail_trl.data import load_demos
from infogail_trl.envs.driving import EGO_FIELDS
from infogail_trl.transforms import trunk_pretraining
from infogail_trl.transforms.resnet_features import ResNetFeatures

try:  # H3 moves the split into the package; the bench's copy until then
    from infogail_trl.evaluation.mode_classifiers import split_by_demonstration
except ImportError:  # pragma: no cover
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from separability import split_by_demonstration

KEYS = ["pixels", "pixels_small", "action", "ego", "mode"]
CS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)
ALPHAS = tuple(10.0 ** np.arange(0, 6))


def pretrained_trunk(
    demos: list[str],
    *,
    workdir: Path,
    arch: str,
    layer: str,
    resize: tuple[int, int],
    epochs: int,
    max_steps: int | None,
    batch_size: int,
    lr: float,
    seed: int,
) -> tuple[Path, dict]:
    """The SimCLR trunk file for these settings (trained by the module's CLI if absent)."""
    tag = f"{arch}_{layer}_simclr_{resize[0]}x{resize[1]}_e{epochs}_m{max_steps}_b{batch_size}"
    path = workdir / f"{tag}_lr{lr:g}_s{seed}.pt"
    if not path.exists():
        argv = ["--demos", *demos, "--arch", arch, "--layer", layer, "--resize", *map(str, resize)]
        argv += ["--epochs", str(epochs), "--batch-size", str(batch_size), "--lr", str(lr)]
        argv += ["--seed", str(seed), "--out", str(path)]
        if max_steps is not None:
            argv += ["--max-steps", str(max_steps)]
        if trunk_pretraining.main(argv) != 0:
            raise SystemExit(f"trunk_weights: pre-training failed for {demos}")
    return path, json.loads(Path(f"{path}.json").read_text())


def recalibrated_random(
    pixels: torch.Tensor,
    path: Path,
    *,
    arch: str,
    layer: str,
    resize: tuple[int, int],
    frames: int = 1024,
) -> Path:
    """The random-init trunk with its BatchNorm statistics measured on ``frames`` frames.

    The control that tells what SimCLR adds beyond BatchNorm statistics that fit the frames
    (a random trunk's are the initial mean 0 / variance 1).
    """
    if path.exists():
        return path
    t = ResNetFeatures(arch=arch, layer=layer, weights=None, resize=resize)
    for m in t.trunk.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.reset_running_stats()
            m.momentum = None  # a cumulative average over all batches
    t.trunk.train()
    order = torch.randperm(len(pixels), generator=torch.Generator().manual_seed(0))[:frames]
    with torch.no_grad():
        for chunk in pixels[order].split(64):
            t.trunk(t._preprocess(chunk, "pixels"))
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(t.trunk.state_dict(), path)
    return path


def features(
    pixels: torch.Tensor, *, arch: str, layer: str, weights: Path | None, resize: tuple[int, int]
) -> tuple[np.ndarray, float]:
    """Frozen-trunk feature maps ``[N, C, h, w]`` of ``pixels`` and the seconds they took."""
    trunk = ResNetFeatures(arch=arch, layer=layer, weights=weights, resize=resize, batch_size=64)
    start = time.perf_counter()
    out = trunk.featurize(TensorDict(pixels=pixels, batch_size=[pixels.shape[0]]))["features"]
    return out.numpy(), time.perf_counter() - start


def probe(
    maps: np.ndarray,
    mode: np.ndarray,
    action: np.ndarray,
    episode: np.ndarray,
    *,
    seed: int,
    state: np.ndarray | None = None,
    regressors: bool = True,
) -> dict[str, float]:
    """Held-out mode accuracy (logistic) and action R2 (ridge, 5-NN) of features ``[N, C, ...]``.

    Each channel is standardised with its mean and std over the train frames and positions
    (per channel, not per entry: an entry almost constant on the train frames, e.g. at the
    border, would otherwise be blown up on the held-out ones), then the maps are flattened. The
    action is ``[acc, steer]``; each gets its own R2, as each column of ``state`` (ridge only).
    """
    from sklearn.linear_model import LogisticRegressionCV, RidgeCV
    from sklearn.metrics import r2_score
    from sklearn.model_selection import GroupKFold
    from sklearn.neighbors import KNeighborsRegressor

    train, test = split_by_demonstration(episode, mode, seed=seed)
    x = maps.astype(np.float64)  # float32 kernels are too ill-conditioned for the small alphas
    axes = (0, *range(2, x.ndim))
    x = (x - x[train].mean(axis=axes, keepdims=True)) / (
        x[train].std(axis=axes, keepdims=True) + 1e-8
    )
    x = x.reshape(len(x), -1)
    xtr, xte = x[train], x[test]
    # An L2-penalised linear model's weights lie in the span of its training rows, so the fits
    # on the coordinates in an orthonormal basis of that span are the same fits, with at most
    # n_train instead of d columns (exact; the 5-NN below uses the full features).
    basis = np.linalg.svd(xtr, full_matrices=False)[2] if xtr.shape[1] > xtr.shape[0] else None
    ztr, zte = (xtr, xte) if basis is None else (xtr @ basis.T, xte @ basis.T)
    folds = list(GroupKFold(n_splits=3).split(xtr, mode[train], episode[train]))
    clf = LogisticRegressionCV(
        Cs=list(CS),
        cv=folds,
        l1_ratios=(0.0,),
        scoring="accuracy",
        max_iter=1000,
        use_legacy_attributes=False,
    ).fit(ztr, mode[train])
    row = {"mode_acc": float((clf.predict(zte) == mode[test]).mean()), "C": float(clf.C_)}
    if regressors:
        ridge = RidgeCV(alphas=ALPHAS, cv=folds).fit(ztr, action[train])
        knn = KNeighborsRegressor(n_neighbors=5).fit(xtr, action[train])
        for name, pred in (("ridge", ridge.predict(zte)), ("knn", knn.predict(xte))):
            r2 = r2_score(action[test], pred, multioutput="raw_values")
            row[f"r2_{name}_acc"], row[f"r2_{name}_steer"] = float(r2[0]), float(r2[1])
        row["alpha"] = float(ridge.alpha_)
    if regressors and state is not None:
        ridge = RidgeCV(alphas=ALPHAS, cv=folds).fit(ztr, state[train])
        r2 = r2_score(state[test], ridge.predict(zte), multioutput="raw_values")
        row.update({f"r2_state_{i}": float(v) for i, v in enumerate(r2)})
    return row


def _mean_std(rows: list[dict], key: str) -> str:
    values = np.array([r[key] for r in rows])
    return f"{values.mean():.3f} +- {values.std():.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demos", nargs="+", required=True, help="demonstration files")
    parser.add_argument("--arch", default="resnet18")
    parser.add_argument("--layers", nargs="+", default=["layer2", "layer3"])
    parser.add_argument("--resize", type=int, nargs=2, default=[55, 100], metavar=("H", "W"))
    parser.add_argument("--stride", type=int, default=4, help="probe every STRIDE-th step")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="split seeds")
    parser.add_argument("--workdir", default="/tmp/trunk_weights", help="pre-trained trunks")
    parser.add_argument("--epochs", type=int, default=1, help="pre-training epochs")
    parser.add_argument("--max-steps", type=int, default=None, help="pre-training steps cap")
    parser.add_argument("--batch-size", type=int, default=64, help="pre-training batch")
    parser.add_argument("--lr", type=float, default=1e-3, help="pre-training learning rate")
    parser.add_argument("--pretrain-seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="JSON file of all rows")
    args = parser.parse_args()
    torch.set_num_threads(1)
    resize = (args.resize[0], args.resize[1])
    deepest = max(args.layers, key=["layer1", "layer2", "layer3", "layer4"].index)
    trunk_path, trunk_info = pretrained_trunk(
        args.demos,
        workdir=Path(args.workdir),
        arch=args.arch,
        layer=deepest,
        resize=resize,
        epochs=args.epochs,
        max_steps=args.max_steps,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.pretrain_seed,
    )
    demos = load_demos(args.demos, keys=KEYS)
    demos = demos[(demos["step"] % args.stride) == 0]
    mode, episode = demos["mode"].numpy(), demos["episode"].numpy()
    action = demos["action"].numpy()
    # what the frame shows of the state: the ego's lateral position and the gap to the lead car
    state = demos["ego"][:, [EGO_FIELDS.index("y"), EGO_FIELDS.index("other_dx")]].numpy()
    print(
        f"{len(demos)} frames ({len(np.unique(episode))} demos, every {args.stride}th step); "
        f"simclr trunk {trunk_path}: {trunk_info['steps']} steps of {trunk_info['batch_size']} "
        f"on {trunk_info['frames']} frames, {trunk_info['seconds']} s, loss "
        f"{trunk_info['loss_first']} -> {trunk_info['loss_last']}",
        flush=True,
    )
    results = []
    bn_path = recalibrated_random(
        demos["pixels"],
        Path(args.workdir) / f"{args.arch}_{deepest}_random_bn_{resize[0]}x{resize[1]}.pt",
        arch=args.arch,
        layer=deepest,
        resize=resize,
    )
    paths = {"random": None, "random+bn": bn_path, "simclr": trunk_path}
    candidates = [(layer, w) for layer in args.layers for w in paths]
    for layer, name in [*candidates, ("pixels_small", "pixels 50x50")]:
        if layer == "pixels_small":
            maps, seconds = demos["pixels_small"].float().div(255.0).numpy(), 0.0
        else:
            cache = Path(args.workdir) / f"features_{layer}_{name}_{Path(args.demos[0]).stem}"
            cache = cache.with_name(f"{cache.name}_n{len(args.demos)}_stride{args.stride}.npz")
            if cache.exists():  # same trunk file, frames and resize
                saved = np.load(cache)
                maps, seconds = saved["maps"], float(saved["seconds"])
            else:
                maps, seconds = features(
                    demos["pixels"], arch=args.arch, layer=layer, weights=paths[name], resize=resize
                )
                atomic_write(cache, functools.partial(np.savez, maps=maps, seconds=seconds))
        rows = [probe(maps, mode, action, episode, seed=s, state=state) for s in args.seeds]
        if layer != "pixels_small":
            pooled = maps.mean(axis=(2, 3))
            for row, s in zip(rows, args.seeds, strict=True):
                pooled_row = probe(pooled, mode, action, episode, seed=s, regressors=False)
                row["mode_acc_pooled"] = pooled_row["mode_acc"]
        result = {
            "layer": layer,
            "weights": name if name != "simclr" else f"simclr ({trunk_path.name})",
            "feature_shape": list(maps.shape[1:]),
            "featurize_s": round(seconds, 1),
            "rows": rows,
        }
        results.append(result)
        print(json.dumps(result), flush=True)
    print(
        f"\n{args.arch} on {resize[0]}x{resize[1]} frames, {len(args.seeds)} split seeds "
        f"(mean +- std), {len(demos)} frames of {args.demos}\n"
    )
    print(
        "| features | weights | shape | mode acc | mode acc pooled | R2 ridge acc | "
        "R2 ridge steer | R2 5-NN acc | R2 5-NN steer | R2 ridge ego y | R2 ridge lead dx | "
        "featurize s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        pooled = _mean_std(r["rows"], "mode_acc_pooled") if r["layer"] != "pixels_small" else "-"
        shape = "x".join(map(str, r["feature_shape"]))
        print(
            f"| {r['layer']} | {r['weights']} | {shape} | {_mean_std(r['rows'], 'mode_acc')} | "
            f"{pooled} | "
            + " | ".join(
                _mean_std(r["rows"], f"r2_{m}_{a}")
                for m in ("ridge", "knn")
                for a in ("acc", "steer")
            )
            + f" | {_mean_std(r['rows'], 'r2_state_0')} | {_mean_std(r['rows'], 'r2_state_1')}"
            + f" | {r['featurize_s']} |"
        )
    if args.out:
        Path(args.out).write_text(
            json.dumps({"trunk": trunk_info, "results": results}, indent=2) + "\n"
        )


if __name__ == "__main__":
    main()

"""How separable are the driving modes? Supervised classifiers of single (frame, aux, action).

The paper's supervised baselines on "pass" (Table 1): SVM 85.8 %, CNN 90.8 %. This trains, with
the true mode labels, an SVM (scikit-learn: PCA of the 50x50 frames + aux + action, RBF kernel)
and a small CNN (the 50x50 frame, then aux and action) on 70 % of the demonstrations of each
mode and reports the accuracy on the other 30 % (the split is by demonstration, never by step).
It measures how much of each demonstration the modes share, i.e. the ceiling of a posterior's
accuracy on these demos.

    .venv/bin/python bench/separability.py --demos data/demos/pass_e40_h100_s0.mcap
    .venv/bin/python bench/separability.py --demos a.mcap --seeds 0 1 2 --out sep.json

Needs scikit-learn (``pip install scikit-learn``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from infogail_trl.data import load_demos

KEYS = ["pixels_small", "aux", "action", "mode"]


def split_by_demonstration(
    episode: np.ndarray, mode: np.ndarray, *, train_share: float = 0.7, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks (train, test) of the steps: ``train_share`` of each mode's episodes train.

    Example:
        >>> import numpy as np
        >>> ep = np.repeat(np.arange(10), 3); mode = np.repeat(np.arange(10) % 2, 3)
        >>> train, test = split_by_demonstration(ep, mode, seed=0)
        >>> int(train.sum()), int(test.sum()), bool((train ^ test).all())
        (24, 6, True)
    """
    rng = np.random.default_rng(seed)
    train_eps: list[int] = []
    for m in np.unique(mode):
        eps = np.unique(episode[mode == m])
        rng.shuffle(eps)
        train_eps.extend(eps[: int(round(train_share * len(eps)))].tolist())
    train = np.isin(episode, train_eps)
    return train, ~train


def svm_accuracy(
    frames: np.ndarray,
    vectors: np.ndarray,
    labels: np.ndarray,
    train: np.ndarray,
    test: np.ndarray,
    *,
    components: int = 100,
    seed: int = 0,
) -> float:
    """Held-out accuracy of ``StandardScaler -> PCA(frames) + aux/action -> SVC(rbf)``."""
    from sklearn.decomposition import PCA
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    flat = frames.reshape(len(frames), -1).astype(np.float32) / 255.0
    pca = PCA(n_components=components, random_state=seed).fit(flat[train])
    x = np.concatenate([pca.transform(flat), vectors], axis=1)
    scaler = StandardScaler().fit(x[train])
    x = scaler.transform(x)
    clf = SVC(C=1.0, kernel="rbf", gamma="scale").fit(x[train], labels[train])
    return float((clf.predict(x[test]) == labels[test]).mean())


class SmallCNN(nn.Module):
    """Three strided convolutions on the 50x50 frame, then an MLP with aux and action."""

    def __init__(self, *, vector_dim: int, num_classes: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2),
            nn.ReLU(),
            nn.Conv2d(16, 32, 5, stride=2),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n = self.conv(torch.zeros(1, 3, 50, 50)).shape[1]
        self.head = nn.Sequential(
            nn.Linear(n + vector_dim, 64), nn.ReLU(), nn.Linear(64, num_classes)
        )

    def forward(self, frames: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.conv(frames), vectors], dim=-1))


def cnn_accuracy(
    frames: np.ndarray,
    vectors: np.ndarray,
    labels: np.ndarray,
    train: np.ndarray,
    test: np.ndarray,
    *,
    epochs: int = 15,
    seed: int = 0,
) -> float:
    """Held-out accuracy of :class:`SmallCNN` trained ``epochs`` epochs (Adam, batch 128)."""
    torch.manual_seed(seed)
    f = torch.as_tensor(frames).float() / 255.0
    v = torch.as_tensor(vectors).float()
    y = torch.as_tensor(labels).long()
    tr, te = torch.as_tensor(train), torch.as_tensor(test)
    model = SmallCNN(vector_dim=v.shape[1], num_classes=int(y.max()) + 1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    idx = tr.nonzero().squeeze(1)
    for _ in range(epochs):
        for batch in idx[torch.randperm(len(idx))].split(128):
            loss = nn.functional.cross_entropy(model(f[batch], v[batch]), y[batch])
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        pred = torch.cat(
            [model(f[b], v[b]).argmax(-1) for b in te.nonzero().squeeze(1).split(1024)]
        )
    return float((pred == y[te]).float().mean())


def measure(path: str, *, seed: int = 0, epochs: int = 15) -> dict:
    """SVM and CNN held-out accuracy on one demonstration file (one split seed)."""
    demos = load_demos(path, keys=KEYS)
    frames = demos["pixels_small"].numpy()
    vectors = torch.cat([demos["aux"], demos["action"]], dim=-1).numpy()
    labels, episode = demos["mode"].numpy(), demos["episode"].numpy()
    train, test = split_by_demonstration(episode, labels, seed=seed)
    t0 = time.perf_counter()
    svm = svm_accuracy(frames, vectors, labels, train, test, seed=seed)
    t1 = time.perf_counter()
    cnn = cnn_accuracy(frames, vectors, labels, train, test, epochs=epochs, seed=seed)
    t2 = time.perf_counter()
    return {
        "demos": str(path),
        "seed": seed,
        "episodes": int(len(np.unique(episode))),
        "train_steps": int(train.sum()),
        "test_steps": int(test.sum()),
        "svm": round(svm, 4),
        "cnn": round(cnn, 4),
        "svm_s": round(t1 - t0, 1),
        "cnn_s": round(t2 - t1, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demos", nargs="+", required=True, help="demonstration files")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="split seeds")
    parser.add_argument("--epochs", type=int, default=15, help="CNN epochs")
    parser.add_argument("--out", default=None, help="JSON-lines file; rows there are skipped")
    args = parser.parse_args()
    torch.set_num_threads(1)
    done = set()
    if args.out and Path(args.out).exists():
        for line in Path(args.out).read_text().splitlines():
            row = json.loads(line)
            done.add((row["demos"], row["seed"]))
    for path in args.demos:
        for seed in args.seeds:
            if (str(path), seed) in done:
                continue
            row = measure(path, seed=seed, epochs=args.epochs)
            print(json.dumps(row), flush=True)
            if args.out:
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()

"""Classify the mode of single (frame, aux, action) pairs: the paper's Table 1 and its split.

The paper's Table 1 (pass) scores how well each method tells the expert's modes apart from one
(s, a) pair: chance 50 %, K-means 55.4, PCA 61.7, InfoGAIL's posterior Q 81.9, SVM 85.8, CNN
90.8 (:data:`PAPER_TABLE1_PASS`). Here every row is measured the same way
(:func:`heldout_accuracy`):

1. the demonstrations are split by demonstration, ``1 - heldout_share`` of each mode's episodes
   for training and the rest held out (:func:`split_demos`, :func:`split_by_demonstration`);
   the training pipeline uses the same split, so Q never sees the held-out episodes;
2. each method is fitted on the train split (supervised ones with the true modes, unsupervised
   ones and Q without them);
3. its outputs (cluster, class or code index) are matched one-to-one to the modes with the
   project's Hungarian matching (:func:`~infogail_trl.evaluation.posterior_accuracy`) **on the
   train split**, and that fixed matching is scored on the held-out split. (The paper's draft
   says its unsupervised rows were scored on all demonstrations; here every row, Q's too, uses
   the rule above. A supervised classifier's matching is the identity unless it is worse than
   chance on its own training data.)

Chance is the held-out share of the most frequent mode. Every method reads the same inputs
(:class:`PairFeatures`): the 50x50 frame ``pixels_small`` (uint8 scaled to [0, 1]) and the
vectors ``aux`` and ``action``, as Q does.

- :func:`fit_kmeans`: K-means (k = number of modes) on the standardised pixels + aux + action.
- :func:`fit_pca_clusters`: "PCA", which the paper does not define. Read here as the classic
  PCA classifier of one unlabeled direction: project the standardised inputs onto the first
  ``k - 1`` principal components and cluster them with K-means (k modes); with two modes this
  is a threshold on the first principal component.
- :func:`fit_svm`: PCA-100 of the frame, then aux + action, standardised, RBF ``SVC(C=1)``.
- :func:`fit_cnn`: :class:`SmallCNN`, 3 strided convolutions on the frame then an MLP with
  aux + action, Adam.
- :func:`mode_classifier_table` gives all rows (and Q's, given a trained posterior);
  :func:`mode_classifier_markdown` formats one or more tables (e.g. three split seeds).

scikit-learn (a core dependency) is imported when a method is fitted.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import NestedKey, TensorDictBase
from torch import nn

from infogail_trl.evaluation.matching import CodePredictor, as_labels, posterior_accuracy

__all__ = [
    "METHODS",
    "PAPER_TABLE1_PASS",
    "FittedClassifier",
    "PairFeatures",
    "SmallCNN",
    "fit_cnn",
    "fit_kmeans",
    "fit_pca_clusters",
    "fit_svm",
    "heldout_accuracy",
    "mode_classifier_markdown",
    "mode_classifier_table",
    "split_by_demonstration",
    "split_demos",
]

#: The baselines :func:`mode_classifier_table` can fit, in the paper's order.
METHODS = ("kmeans", "pca", "svm", "cnn")
#: The paper's Table 1 (pass, its own test set), for comparison.
PAPER_TABLE1_PASS = {
    "chance": 0.5,
    "kmeans": 0.554,
    "pca": 0.617,
    "infogail": 0.819,
    "svm": 0.858,
    "cnn": 0.908,
}
_LABELS = {
    "chance": "Chance",
    "kmeans": "K-means",
    "pca": "PCA",
    "infogail": "InfoGAIL (Q)",
    "svm": "SVM",
    "cnn": "CNN",
}
_KINDS = {
    "chance": "-",
    "kmeans": "unsupervised",
    "pca": "unsupervised",
    "infogail": "unsupervised",
    "svm": "supervised",
    "cnn": "supervised",
}
_PREDICT_CHUNK = 4096


# --------------------------------------------------------------------------------------- split
def split_by_demonstration(
    episode: np.ndarray | torch.Tensor,
    mode: np.ndarray | torch.Tensor,
    *,
    heldout_share: float = 0.3,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks ``(train, heldout)`` over the steps: whole demonstrations, per mode.

    Each mode's episodes are shuffled (``numpy.random.default_rng(seed)``, modes in increasing
    order) and ``round((1 - heldout_share) * n)`` of them train; an episode is never on both
    sides. ``episode`` and ``mode`` are ``[N]`` (one entry per step, or one per episode).

    Raises:
        ValueError: shapes differ, an episode has several modes, ``heldout_share`` is outside
            (0, 1), or a mode has too few episodes for both sides.

    Example:
        >>> import numpy as np
        >>> ep = np.repeat(np.arange(10), 3); mode = np.repeat(np.arange(10) % 2, 3)
        >>> train, heldout = split_by_demonstration(ep, mode, seed=0)
        >>> int(train.sum()), int(heldout.sum()), bool((train ^ heldout).all())
        (24, 6, True)
    """
    episode, mode = np.asarray(episode), np.asarray(mode)
    if episode.ndim != 1 or episode.shape != mode.shape:
        raise ValueError(
            f"split_by_demonstration: episode {episode.shape} and mode {mode.shape} must both "
            "be [N]"
        )
    if not 0.0 < heldout_share < 1.0:
        raise ValueError(f"split_by_demonstration: heldout_share={heldout_share} not in (0, 1)")
    pairs = np.unique(np.stack([episode, mode]), axis=1)
    ids, counts = np.unique(pairs[0], return_counts=True)
    if (counts > 1).any():
        bad = ids[counts > 1][0]
        raise ValueError(
            f"split_by_demonstration: episode {bad} has several modes "
            f"{sorted(pairs[1][pairs[0] == bad].tolist())}; a demonstration must follow one"
        )
    rng = np.random.default_rng(seed)
    train_eps: list[int] = []
    for m in np.unique(mode):
        eps = np.unique(episode[mode == m])
        rng.shuffle(eps)
        n_train = int(round((1.0 - heldout_share) * len(eps)))
        if not 0 < n_train < len(eps):
            raise ValueError(
                f"split_by_demonstration: mode {m} has {len(eps)} episode(s): with "
                f"heldout_share={heldout_share} one side would get none (need at least 2 and "
                "a share that leaves one on each side)"
            )
        train_eps.extend(eps[:n_train].tolist())
    train = np.isin(episode, train_eps)
    return train, ~train


def split_demos(
    demos: TensorDictBase,
    *,
    heldout_share: float = 0.3,
    seed: int = 0,
    mode_key: NestedKey = "mode",
    episode_key: NestedKey = "episode",
) -> tuple[TensorDictBase, TensorDictBase]:
    """``(train, heldout)`` demonstrations, split by demonstration within each mode.

    ``demos`` is episode-batched ``[n_episodes, T]`` (``mode_key`` ``[n_episodes, T]``,
    constant along T; each row one episode) or flat ``[N]`` as
    :func:`~infogail_trl.data.load_demos` returns it (episode ids under ``episode_key``). The
    split is :func:`split_by_demonstration`'s, so a given ``seed`` gives the same split for both
    layouts and for every caller (the training pipeline and :func:`mode_classifier_table`).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> demos = TensorDict(mode=torch.arange(10).remainder(2)[:, None].expand(10, 4),
        ...                    batch_size=[10, 4])
        >>> train, heldout = split_demos(demos, seed=0)
        >>> train.batch_size, heldout.batch_size, heldout["mode"][:, 0].tolist()
        (torch.Size([8, 4]), torch.Size([2, 4]), [0, 1])
    """
    keys = demos.keys(True)
    if mode_key not in keys:
        raise KeyError(
            f"split_demos: the demonstrations have no {mode_key!r} entry (the mode of each "
            f"step); keys are {sorted(str(k) for k in demos.keys(True, True))}"
        )
    mode = demos.get(mode_key)
    if mode.shape[demos.ndim :].numel() != 1:
        raise ValueError(
            f"split_demos: {mode_key!r} must hold one label per step, got shape "
            f"{tuple(mode.shape)} for batch {tuple(demos.batch_size)}"
        )
    mode = mode.reshape(demos.batch_size)
    if demos.ndim == 2:
        if not (mode == mode[:, :1]).all():
            row = int((mode != mode[:, :1]).any(1).nonzero()[0])
            raise ValueError(
                f"split_demos: {mode_key!r} changes along episode row {row}; each row of "
                "[n_episodes, T] demonstrations must follow one mode"
            )
        episode, mode = torch.arange(demos.shape[0]), mode[:, 0]
    elif demos.ndim == 1:
        if episode_key not in keys:
            raise KeyError(
                f"split_demos: flat [N] demonstrations need episode ids under {episode_key!r} "
                "(as load_demos writes them), or pass them as [n_episodes, T]"
            )
        episode = demos.get(episode_key).reshape(-1)
    else:
        raise ValueError(
            f"split_demos: expected [n_episodes, T] or flat [N] demonstrations, got batch "
            f"{tuple(demos.batch_size)}"
        )
    train, heldout = split_by_demonstration(
        episode.cpu(), mode.cpu(), heldout_share=heldout_share, seed=seed
    )
    return demos[torch.from_numpy(train)], demos[torch.from_numpy(heldout)]


# ------------------------------------------------------------------------------------ features
@dataclass(frozen=True)
class PairFeatures:
    """What every classifier reads from a (s, a) pair: one frame and some vectors.

    ``frames(td)`` is ``[N, C, H, W]`` float (uint8 scaled to [0, 1]); ``vectors(td)`` the
    concatenation of ``vector_keys`` ``[N, D]``; ``flat(td)`` both as one ``[N, C*H*W + D]``
    array; ``labels(td)`` the modes ``[N]``. Leading batch dims are flattened.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(pixels_small=torch.zeros(2, 5, 3, 4, 4, dtype=torch.uint8),
        ...                 aux=torch.zeros(2, 5, 3), action=torch.zeros(2, 5, 2),
        ...                 batch_size=[2, 5])
        >>> PairFeatures().flat(td).shape
        (10, 53)
    """

    frame_key: NestedKey = "pixels_small"
    vector_keys: tuple[NestedKey, ...] = ("aux", "action")
    mode_key: NestedKey = "mode"

    def _get(self, td: TensorDictBase, key: NestedKey) -> torch.Tensor:
        if key not in td.keys(True):
            raise KeyError(
                f"PairFeatures: the demonstrations have no {key!r} entry; keys are "
                f"{sorted(str(k) for k in td.keys(True, True))}"
            )
        value = td.get(key)
        return value.reshape(td.numel(), *value.shape[td.ndim :])

    def frames(self, td: TensorDictBase) -> torch.Tensor:
        frames = self._get(td, self.frame_key)
        if frames.ndim != 4:
            raise ValueError(
                f"PairFeatures: {self.frame_key!r} must be [..., C, H, W] frames, got "
                f"{tuple(td.get(self.frame_key).shape)} for batch {tuple(td.batch_size)}"
            )
        return frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()

    def vectors(self, td: TensorDictBase) -> torch.Tensor:
        parts = [self._get(td, k).reshape(td.numel(), -1).float() for k in self.vector_keys]
        return torch.cat(parts, dim=-1) if parts else torch.zeros(td.numel(), 0)

    def flat(self, td: TensorDictBase) -> np.ndarray:
        frames = self.frames(td).reshape(td.numel(), -1)
        return torch.cat([frames, self.vectors(td)], dim=-1).numpy()

    def labels(self, td: TensorDictBase) -> torch.Tensor:
        mode = self._get(td, self.mode_key)
        if mode.shape[1:].numel() != 1:
            raise ValueError(
                f"PairFeatures: {self.mode_key!r} must hold one label per pair, got "
                f"{tuple(td.get(self.mode_key).shape)} for batch {tuple(td.batch_size)}"
            )
        return as_labels(f"PairFeatures: {self.mode_key!r}", mode.reshape(-1))


@dataclass
class FittedClassifier:
    """A fitted method as a :class:`~infogail_trl.evaluation.CodePredictor`.

    ``predict(td)`` gives its cluster or class index ``[N]`` (``td`` flattened) in
    ``[0, latent_dim)``; ``name`` says which method it is.
    """

    name: str
    latent_dim: int
    predict_flat: Callable[[TensorDictBase], np.ndarray | torch.Tensor]

    def predict(self, tensordict: TensorDictBase) -> torch.Tensor:
        return torch.as_tensor(np.asarray(self.predict_flat(tensordict))).long().reshape(-1)


# ------------------------------------------------------------------------------ unsupervised
def _cluster_classifier(
    name: str,
    project: Any,
    train: TensorDictBase,
    *,
    num_modes: int,
    seed: int,
    n_init: int,
    features: PairFeatures,
) -> FittedClassifier:
    """Fit ``project`` (an unfitted scikit-learn transformer) on ``train``'s flat features, then
    ``KMeans(num_modes, n_init, random_state=seed)`` on the projection; predicts through both."""
    from sklearn.cluster import KMeans

    x = features.flat(train)
    project = project.fit(x)
    km = KMeans(n_clusters=num_modes, n_init=n_init, random_state=seed).fit(project.transform(x))
    return FittedClassifier(
        name, num_modes, lambda td: km.predict(project.transform(features.flat(td)))
    )


def fit_kmeans(
    train: TensorDictBase,
    *,
    num_modes: int,
    seed: int = 0,
    features: PairFeatures = PairFeatures(),
    n_init: int = 10,
) -> FittedClassifier:
    """K-means with ``num_modes`` clusters on the standardised frame pixels + vectors.

    No labels are used; fitted on ``train`` (scaler and clusters).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(pixels_small=torch.zeros(6, 1, 2, 2, dtype=torch.uint8),
        ...                 aux=torch.tensor([[0.], [0.1], [0.], [5.], [5.1], [5.]]),
        ...                 action=torch.zeros(6, 0), batch_size=[6])
        >>> km = fit_kmeans(td, num_modes=2)
        >>> p = km.predict(td).tolist(); p[:3] == [p[0]] * 3 and p[3:] == [1 - p[0]] * 3
        True
    """
    from sklearn.preprocessing import StandardScaler

    return _cluster_classifier(
        "kmeans",
        StandardScaler(),
        train,
        num_modes=num_modes,
        seed=seed,
        n_init=n_init,
        features=features,
    )


def fit_pca_clusters(
    train: TensorDictBase,
    *,
    num_modes: int,
    seed: int = 0,
    features: PairFeatures = PairFeatures(),
    n_init: int = 10,
) -> FittedClassifier:
    """The "PCA" row: K-means (``num_modes``) on the first ``num_modes - 1`` principal components.

    The standardised frame pixels + vectors are projected onto their leading principal
    components (fitted on ``train``, no labels); with two modes, the clustering is a threshold
    on the first component. The paper names this row "PCA" without defining it; this is the
    reading of the module docstring.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(pixels_small=torch.zeros(6, 1, 2, 2, dtype=torch.uint8),
        ...                 aux=torch.tensor([[0., 1.], [.1, 1.], [0., 1.1], [5., 3.],
        ...                                   [5.1, 3.], [5., 3.2]]),
        ...                 action=torch.zeros(6, 0), batch_size=[6])
        >>> p = fit_pca_clusters(td, num_modes=2).predict(td).tolist()
        >>> p[:3] == [p[0]] * 3 and p[3:] == [1 - p[0]] * 3
        True
    """
    from sklearn.decomposition import PCA
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    project = make_pipeline(
        StandardScaler(), PCA(n_components=max(num_modes - 1, 1), random_state=seed)
    )
    return _cluster_classifier(
        "pca", project, train, num_modes=num_modes, seed=seed, n_init=n_init, features=features
    )


# -------------------------------------------------------------------------------- supervised
def fit_svm(
    train: TensorDictBase,
    *,
    num_modes: int,
    seed: int = 0,
    features: PairFeatures = PairFeatures(),
    components: int = 100,
    C: float = 1.0,
) -> FittedClassifier:
    """``PCA(frame pixels) + vectors -> StandardScaler -> SVC(rbf)``, fitted with the modes.

    ``components`` principal components of the frame (at most the train size), then the
    vectors, standardised; ``SVC(C=C, kernel="rbf", gamma="scale")``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(pixels_small=torch.arange(24, dtype=torch.uint8).view(6, 1, 2, 2),
        ...                 aux=torch.tensor([[0.], [.1], [0.], [5.], [5.1], [5.]]),
        ...                 action=torch.zeros(6, 0), mode=torch.tensor([0, 0, 0, 1, 1, 1]),
        ...                 batch_size=[6])
        >>> fit_svm(td, num_modes=2, components=2).predict(td).tolist()
        [0, 0, 0, 1, 1, 1]
    """
    from sklearn.decomposition import PCA
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    flat = features.frames(train).reshape(train.numel(), -1).numpy()
    n_components = min(components, *flat.shape)
    pca = PCA(n_components=n_components, random_state=seed).fit(flat)

    def inputs(td: TensorDictBase) -> np.ndarray:
        frames = features.frames(td).reshape(td.numel(), -1).numpy()
        return np.concatenate([pca.transform(frames), features.vectors(td).numpy()], axis=1)

    x = inputs(train)
    scaler = StandardScaler().fit(x)
    clf = SVC(C=C, kernel="rbf", gamma="scale").fit(
        scaler.transform(x), features.labels(train).numpy()
    )
    return FittedClassifier("svm", num_modes, lambda td: clf.predict(scaler.transform(inputs(td))))


class SmallCNN(nn.Module):
    """Three strided convolutions on the frame, then an MLP with the vectors.

    Example:
        >>> import torch
        >>> SmallCNN(frame_shape=(3, 50, 50), vector_dim=5, num_classes=2)(
        ...     torch.zeros(4, 3, 50, 50), torch.zeros(4, 5)).shape
        torch.Size([4, 2])
    """

    def __init__(
        self,
        *,
        vector_dim: int,
        num_classes: int,
        frame_shape: Sequence[int] = (3, 50, 50),
    ) -> None:
        super().__init__()
        channels, height, width = (int(s) for s in frame_shape)
        if min(height, width) < 21:
            raise ValueError(
                f"SmallCNN: frames of {height}x{width} are too small for its three strided "
                "convolutions (at least 21x21)"
            )
        self.conv = nn.Sequential(
            nn.Conv2d(channels, 16, 5, stride=2),
            nn.ReLU(),
            nn.Conv2d(16, 32, 5, stride=2),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n = self.conv(torch.zeros(1, channels, height, width)).shape[1]
        self.head = nn.Sequential(
            nn.Linear(n + vector_dim, 64), nn.ReLU(), nn.Linear(64, num_classes)
        )

    def forward(self, frames: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.conv(frames), vectors], dim=-1))


def fit_cnn(
    train: TensorDictBase,
    *,
    num_modes: int,
    seed: int = 0,
    features: PairFeatures = PairFeatures(),
    epochs: int = 15,
    batch_size: int = 128,
    lr: float = 1e-3,
) -> FittedClassifier:
    """:class:`SmallCNN` trained with the modes: ``epochs`` epochs of Adam, cross-entropy.

    Seeded by ``torch.manual_seed(seed)`` (initialisation and batch order).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(pixels_small=torch.zeros(4, 3, 24, 24, dtype=torch.uint8),
        ...                 aux=torch.zeros(4, 1), action=torch.zeros(4, 1),
        ...                 mode=torch.tensor([0, 1, 0, 1]), batch_size=[4])
        >>> fit_cnn(td, num_modes=2, epochs=1).predict(td).shape
        torch.Size([4])
    """
    torch.manual_seed(seed)
    frames, vectors = features.frames(train), features.vectors(train)
    labels = features.labels(train)
    model = SmallCNN(
        frame_shape=frames.shape[1:], vector_dim=vectors.shape[1], num_classes=num_modes
    )
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(epochs):
        for batch in torch.randperm(len(labels)).split(batch_size):
            loss = nn.functional.cross_entropy(model(frames[batch], vectors[batch]), labels[batch])
            opt.zero_grad()
            loss.backward()
            opt.step()
    model.eval()

    def predict(td: TensorDictBase) -> torch.Tensor:
        f, v = features.frames(td), features.vectors(td)
        with torch.no_grad():
            return torch.cat(
                [model(f[i : i + 1024], v[i : i + 1024]).argmax(-1) for i in range(0, len(f), 1024)]
            )

    return FittedClassifier("cnn", num_modes, predict)


# ------------------------------------------------------------------------------------ scoring
def _predict(predictor: CodePredictor, td: TensorDictBase) -> torch.Tensor:
    params = predictor.parameters() if isinstance(predictor, nn.Module) else iter(())
    device = next(params, torch.empty(0)).device
    flat = td.reshape(-1)
    with torch.no_grad():
        preds = [
            predictor.predict(flat[i : i + _PREDICT_CHUNK].to(device)).reshape(-1).cpu()
            for i in range(0, flat.numel(), _PREDICT_CHUNK)
        ]
    return as_labels("heldout_accuracy: predict", torch.cat(preds))


def heldout_accuracy(
    predictor: CodePredictor,
    train: TensorDictBase,
    heldout: TensorDictBase,
    *,
    mode_key: NestedKey = "mode",
    num_codes: int | None = None,
) -> dict[str, Any]:
    """Held-out accuracy under the code -> mode matching fixed on the train split.

    The matching (Hungarian, :func:`~infogail_trl.evaluation.posterior_accuracy`) is computed
    on ``train``; held-out predictions are mapped through it (an unmatched code counts as an
    error). Returns ``accuracy`` (held-out), ``train_accuracy`` (train, its own matching) and
    ``code_to_mode``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> class Swap:  # perfect on train (relabelled), wrong on held-out under that matching
        ...     def predict(self, td):
        ...         return 1 - td["mode"] if td["train"].all() else td["mode"]
        >>> train = TensorDict(mode=torch.tensor([0, 1]), train=torch.ones(2, dtype=torch.bool),
        ...                    batch_size=[2])
        >>> heldout = TensorDict(mode=torch.tensor([0, 1]), train=torch.zeros(2, dtype=torch.bool),
        ...                      batch_size=[2])
        >>> heldout_accuracy(Swap(), train, heldout)
        {'accuracy': 0.0, 'train_accuracy': 1.0, 'code_to_mode': [1, 0]}
    """
    train_accuracy, code_to_mode = posterior_accuracy(
        predictor, train, mode_key=mode_key, num_codes=num_codes
    )
    if heldout.numel() == 0:
        raise ValueError("heldout_accuracy: the held-out data is empty")
    mode = PairFeatures(mode_key=mode_key).labels(heldout)
    pred = _predict(predictor, heldout)
    if pred.shape != mode.shape:
        raise ValueError(
            f"heldout_accuracy: predict gave {pred.numel()} codes for {mode.numel()} pairs"
        )
    mapping = torch.tensor([*code_to_mode, -1])
    mapped = mapping[pred.clamp(max=len(code_to_mode))]
    return {
        "accuracy": float((mapped == mode).double().mean()),
        "train_accuracy": float(train_accuracy),
        "code_to_mode": code_to_mode,
    }


_FIT = {"kmeans": fit_kmeans, "pca": fit_pca_clusters, "svm": fit_svm, "cnn": fit_cnn}


def mode_classifier_table(
    demos: TensorDictBase,
    *,
    heldout: TensorDictBase | None = None,
    posterior: CodePredictor | None = None,
    methods: Iterable[str] = METHODS,
    seed: int = 0,
    heldout_share: float = 0.3,
    features: PairFeatures = PairFeatures(),
    episode_key: NestedKey = "episode",
    options: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Table 1: every method's held-out accuracy at classifying the mode of single pairs.

    ``demos`` is split with :func:`split_demos` (``heldout_share``, ``seed``), or is the train
    split when ``heldout`` is given. Rows (``result["rows"][name]``, paper order): ``chance``,
    then ``methods`` (:data:`METHODS`), with ``infogail`` (``posterior``'s codes, e.g. a trained
    :class:`~infogail_trl.modules.Posterior`) after the unsupervised ones. Each row has
    ``accuracy``, ``train_accuracy``, ``code_to_mode`` and ``seconds`` (fit + scoring);
    ``options[name]`` passes keywords to that method's ``fit_*`` (e.g. ``{"cnn": {"epochs":
    3}}``). The result is JSON-serialisable.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> g = torch.Generator().manual_seed(0)
        >>> mode = torch.arange(20).remainder(2)[:, None].expand(20, 5)  # 20 episodes x 5 steps
        >>> frames = torch.randint(0, 50, (20, 5, 3, 24, 24), generator=g, dtype=torch.uint8)
        >>> frames[1::2, ..., :12] += 200  # mode 1 (odd episodes): a bright left half
        >>> demos = TensorDict(pixels_small=frames, aux=torch.zeros(20, 5, 3),
        ...                    action=torch.zeros(20, 5, 2), mode=mode, batch_size=[20, 5])
        >>> table = mode_classifier_table(demos, methods=["kmeans"], seed=0)
        >>> table["rows"]["chance"]["accuracy"], table["rows"]["kmeans"]["accuracy"]
        (0.5, 1.0)
    """
    methods = list(methods)
    unknown = [m for m in methods if m not in _FIT]
    if unknown:
        raise ValueError(f"mode_classifier_table: unknown methods {unknown}; known: {METHODS}")
    if heldout is None:
        train, heldout = split_demos(
            demos,
            heldout_share=heldout_share,
            seed=seed,
            mode_key=features.mode_key,
            episode_key=episode_key,
        )
    else:
        train = demos
    labels_train, labels_heldout = features.labels(train), features.labels(heldout)
    num_modes = int(max(labels_train.max(), labels_heldout.max())) + 1

    def episodes(td: TensorDictBase) -> int:
        if td.ndim == 2:
            return int(td.shape[0])
        if episode_key in td.keys(True):
            return int(td.get(episode_key).unique().numel())
        return -1  # a flat split given without episode ids

    counts = torch.bincount(labels_heldout, minlength=num_modes)
    rows: dict[str, dict[str, Any]] = {
        "chance": {"accuracy": float(counts.max() / counts.sum())},
    }
    order = [m for m in ("kmeans", "pca") if m in methods]
    if posterior is not None:
        order.append("infogail")
    order += [m for m in methods if m not in ("kmeans", "pca")]
    options = dict(options or {})
    for name in order:
        t0 = time.perf_counter()
        if name == "infogail":
            predictor, num_codes = posterior, getattr(posterior, "latent_dim", None)
        else:
            predictor = _FIT[name](
                train, num_modes=num_modes, seed=seed, features=features, **options.get(name, {})
            )
            num_codes = predictor.latent_dim
        row = heldout_accuracy(
            predictor, train, heldout, mode_key=features.mode_key, num_codes=num_codes
        )
        rows[name] = {**row, "seconds": round(time.perf_counter() - t0, 2)}
    return {
        "seed": int(seed),
        "heldout_share": float(heldout_share),
        "num_modes": num_modes,
        "episodes": {"train": episodes(train), "heldout": episodes(heldout)},
        "steps": {"train": int(train.numel()), "heldout": int(heldout.numel())},
        "inputs": {
            "frame": str(features.frame_key),
            "vectors": [str(k) for k in features.vector_keys],
        },
        "rule": "fitted and matched (codes -> modes) on the train split, scored on held-out",
        "rows": rows,
    }


def mode_classifier_markdown(
    tables: Mapping[str, Any] | Sequence[Mapping[str, Any]],
    *,
    paper: bool = False,
    digits: int = 3,
) -> str:
    """A markdown table of one or more :func:`mode_classifier_table` results (e.g. split seeds).

    One column per table (``seed <s>``), then the mean (and the sample standard deviation when
    there are several), then the paper's pass numbers if ``paper``.

    Example:
        >>> t = [{"seed": s, "rows": {"chance": {"accuracy": 0.5}, "svm": {"accuracy": a}}}
        ...      for s, a in [(0, 0.9), (1, 0.8)]]
        >>> print(mode_classifier_markdown(t, paper=True))
        | method | kind | seed 0 | seed 1 | mean ± sd | paper (pass) |
        |---|---|---|---|---|---|
        | Chance | - | 0.500 | 0.500 | 0.500 ± 0.000 | 0.500 |
        | SVM | supervised | 0.900 | 0.800 | 0.850 ± 0.071 | 0.858 |
    """
    tables = [tables] if isinstance(tables, Mapping) else list(tables)
    if not tables:
        raise ValueError("mode_classifier_markdown: no tables")
    names: list[str] = []
    for table in tables:
        names += [n for n in table["rows"] if n not in names]
    header = ["method", "kind", *(f"seed {t.get('seed', i)}" for i, t in enumerate(tables))]
    header.append("mean ± sd" if len(tables) > 1 else "mean")
    if paper:
        header.append("paper (pass)")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name in names:
        values = [t["rows"].get(name, {}).get("accuracy") for t in tables]
        present = [v for v in values if v is not None]
        cells = [_LABELS.get(name, name), _KINDS.get(name, "")]
        cells += ["-" if v is None else f"{v:.{digits}f}" for v in values]
        mean = f"{np.mean(present):.{digits}f}" if present else "-"
        if len(tables) > 1 and len(present) > 1:
            mean += f" ± {np.std(present, ddof=1):.{digits}f}"
        cells.append(mean)
        if paper:
            ref = PAPER_TABLE1_PASS.get(name)
            cells.append("-" if ref is None else f"{ref:.{digits}f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)

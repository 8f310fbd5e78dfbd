"""infogail_trl.evaluation.mode_classifiers: the held-out split and the Table 1 rows."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict, TensorDictBase

from infogail_trl.evaluation import (
    PairFeatures,
    heldout_accuracy,
    mode_classifier_markdown,
    mode_classifier_table,
    split_by_demonstration,
    split_demos,
)
from infogail_trl.modules import make_posterior

SIZE = 24
FAST = {"cnn": {"epochs": 8}, "svm": {"components": 10}}


def bar_demos(
    *, episodes_per_mode: int = 20, steps: int = 10, visible: bool = True, seed: int = 0
) -> TensorDict:
    """[2 * episodes_per_mode, steps] pairs: noise frames with a bright bar on the left or right.

    ``visible``: the bar's side is the mode; otherwise it is drawn independently of the mode
    (per step), so nothing in the pairs says the mode.
    """
    g = torch.Generator().manual_seed(seed)
    n = 2 * episodes_per_mode
    mode = (torch.arange(n) % 2)[:, None].expand(n, steps).clone()
    side = mode if visible else torch.randint(0, 2, (n, steps), generator=g)
    frames = torch.randint(0, 60, (n, steps, 3, SIZE, SIZE), generator=g, dtype=torch.uint8)
    left = side.bool()[..., None, None, None].expand_as(frames)
    cols = torch.arange(SIZE)
    bar_left = ((cols >= 2) & (cols < 7)).expand_as(frames)
    bar_right = ((cols >= SIZE - 7) & (cols < SIZE - 2)).expand_as(frames)
    frames[(left & bar_left) | (~left & bar_right)] = 255
    return TensorDict(
        pixels_small=frames,
        aux=torch.randn(n, steps, 3, generator=g),
        action=torch.randn(n, steps, 2, generator=g),
        mode=mode,
        batch_size=[n, steps],
    )


def flat(demos: TensorDict) -> TensorDict:
    n, steps = demos.batch_size
    out = demos.clone()
    out["episode"] = torch.arange(n)[:, None].expand(n, steps).clone()
    return out.reshape(-1)


@pytest.fixture(scope="module")
def separable() -> dict:
    torch.set_num_threads(1)
    return mode_classifier_table(bar_demos(), seed=0, options=FAST)


@pytest.fixture(scope="module")
def independent() -> dict:
    torch.set_num_threads(1)
    return mode_classifier_table(bar_demos(visible=False), seed=0, options=FAST)


# ------------------------------------------------------------------------------------ split
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_split_whole_episodes_per_mode(seed):
    demos = flat(bar_demos())
    train, heldout = split_demos(demos, seed=seed)
    tr, he = set(train["episode"].tolist()), set(heldout["episode"].tolist())
    assert not tr & he and len(tr | he) == 40
    for m in (0, 1):
        assert train["episode"][train["mode"] == m].unique().numel() == 14
        assert heldout["episode"][heldout["mode"] == m].unique().numel() == 6
    assert train.numel() + heldout.numel() == demos.numel()


def test_split_same_for_both_layouts_and_seeded():
    demos = bar_demos()
    train2d, heldout2d = split_demos(demos, seed=3)
    train, heldout = split_demos(flat(demos), seed=3)
    assert torch.equal(train2d.reshape(-1)["pixels_small"], train["pixels_small"])
    assert torch.equal(heldout2d.reshape(-1)["mode"], heldout["mode"])
    other, _ = split_demos(flat(demos), seed=4)
    assert not torch.equal(other["episode"].unique(), train["episode"].unique())


def test_split_by_demonstration_masks():
    episode = np.repeat(np.arange(8), 2)
    mode = np.repeat([0, 1, 0, 1, 0, 1, 0, 1], 2)
    train, heldout = split_by_demonstration(episode, mode, heldout_share=0.25, seed=0)
    assert (train ^ heldout).all()
    assert set(episode[train]).isdisjoint(episode[heldout])
    assert len(set(episode[heldout])) == 2 and sorted(set(mode[heldout])) == [0, 1]


def test_split_errors():
    demos = bar_demos(episodes_per_mode=3)
    with pytest.raises(KeyError, match="no 'mode' entry"):
        split_demos(demos.exclude("mode"))
    with pytest.raises(KeyError, match="'episode'"):
        split_demos(demos.reshape(-1))
    few = demos[torch.tensor([0, 1, 2, 4])]  # modes 0, 1, 0, 0: one episode of mode 1
    with pytest.raises(ValueError, match="mode 1 has 1 episode"):
        split_demos(few)
    mixed = demos.clone()
    mixed["mode"][2, 5] = 1
    with pytest.raises(ValueError, match="changes along episode row 2"):
        split_demos(mixed)
    flat_mixed = flat(demos)
    flat_mixed["mode"][3] = 1 - flat_mixed["mode"][3]
    with pytest.raises(ValueError, match="episode 0 has several modes"):
        split_demos(flat_mixed)
    with pytest.raises(ValueError, match="heldout_share=1.0"):
        split_demos(demos, heldout_share=1.0)
    with pytest.raises(ValueError, match="one side would get none"):
        split_demos(demos, heldout_share=0.1)  # round(0.9 * 3) = 3 train episodes of 3
    with pytest.raises(ValueError, match=r"\[n_episodes, T\] or flat"):
        split_demos(demos.unsqueeze(0))


# ------------------------------------------------------------------------------------- table
def test_separable_modes(separable):
    rows = separable["rows"]
    assert list(rows) == ["chance", "kmeans", "pca", "svm", "cnn"]
    assert rows["chance"]["accuracy"] == 0.5
    assert rows["svm"]["accuracy"] > 0.9
    assert rows["cnn"]["accuracy"] > 0.9
    for name in ("svm", "cnn"):
        assert rows[name]["code_to_mode"] == [0, 1]  # supervised: identity matching
    # the bar's side is the strongest direction in the pixels: the unsupervised rows find it
    assert rows["kmeans"]["accuracy"] > 0.9 and rows["pca"]["accuracy"] > 0.9
    assert separable["episodes"] == {"train": 28, "heldout": 12}
    assert separable["steps"] == {"train": 280, "heldout": 120}


def test_independent_labels_all_chance(independent):
    rows = independent["rows"]
    chance = rows["chance"]["accuracy"]
    assert chance == 0.5
    for name in ("kmeans", "pca", "svm", "cnn"):
        assert abs(rows[name]["accuracy"] - chance) < 0.15, (name, rows[name])


def test_markdown(separable, independent):
    text = mode_classifier_markdown([separable, independent], paper=True)
    lines = text.splitlines()
    assert lines[0] == "| method | kind | seed 0 | seed 0 | mean ± sd | paper (pass) |"
    assert len(lines) == 2 + 5
    svm = next(line for line in lines if line.startswith("| SVM |"))
    assert svm.endswith("| 0.858 |")
    assert f"{separable['rows']['svm']['accuracy']:.3f}" in svm


class Relabelled:
    """Predicts the true mode through ``perm`` (on train) or ``heldout_perm`` (held-out)."""

    latent_dim = 3

    def __init__(self, perm: list[int], heldout_perm: list[int], train_episodes: set[int]):
        self.perm, self.heldout_perm = torch.tensor(perm), torch.tensor(heldout_perm)
        self.train_episodes = train_episodes

    def predict(self, td: TensorDictBase) -> torch.Tensor:
        is_train = torch.tensor([int(e) in self.train_episodes for e in td["episode"]])
        return torch.where(is_train, self.perm[td["mode"]], self.heldout_perm[td["mode"]])


def test_infogail_row_matched_on_train():
    demos = flat(bar_demos(episodes_per_mode=5, steps=4))
    train, heldout = split_demos(demos, seed=0)
    episodes = set(train["episode"].tolist())
    # 3 codes for 2 modes: code 2 -> mode 0, code 0 -> mode 1 on train, code 1 unmatched
    same = Relabelled([2, 0], [2, 0], episodes)
    table = mode_classifier_table(train, heldout=heldout, posterior=same, methods=[])
    assert list(table["rows"]) == ["chance", "infogail"]
    assert table["rows"]["infogail"]["accuracy"] == 1.0
    assert table["rows"]["infogail"]["code_to_mode"] == [1, -1, 0]
    # the matching is fixed on train: a permutation only on held-out scores 0, not 1
    swapped = heldout_accuracy(Relabelled([2, 0], [0, 2], episodes), train, heldout)
    assert swapped["accuracy"] == 0.0 and swapped["train_accuracy"] == 1.0
    # a code never seen on train is an error on held-out
    unseen = heldout_accuracy(Relabelled([2, 0], [1, 0], episodes), train, heldout)
    assert unseen["accuracy"] == pytest.approx(0.5)


def test_infogail_row_with_a_posterior_module():
    demos = bar_demos(episodes_per_mode=4, steps=3)
    q = make_posterior(
        observation_shape=(3, SIZE, SIZE),
        observation_key="pixels_small",
        aux_dim=3,
        action_dim=2,
        latent_dim=2,
        conv_channels=(4, 4),
        conv_strides=(2, 2),
    )
    table = mode_classifier_table(demos, posterior=q, methods=[])
    row = table["rows"]["infogail"]
    assert 0.0 <= row["accuracy"] <= 1.0 and len(row["code_to_mode"]) == 2


def test_table_errors():
    demos = bar_demos(episodes_per_mode=3, steps=2)
    with pytest.raises(ValueError, match="unknown methods"):
        mode_classifier_table(demos, methods=["svm", "lda"])
    with pytest.raises(KeyError, match="no 'pixels_small' entry"):
        mode_classifier_table(demos.exclude("pixels_small"), methods=["kmeans"])
    with pytest.raises(KeyError, match="no 'speed' entry"):
        mode_classifier_table(
            demos, methods=["kmeans"], features=PairFeatures(vector_keys=("speed",))
        )

"""infogail_trl.evaluation.matching: posterior accuracy and code/mode metrics under matching."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDictBase

from infogail_trl.evaluation import code_mode_metrics, match_codes, posterior_accuracy
from infogail_trl.modules import make_posterior


class LabelPosterior:
    """A 'posterior' that reads the true label and relabels it: ``predict = perm[mode]``."""

    def __init__(self, perm: list[int], latent_dim: int | None = None) -> None:
        self.perm = torch.tensor(perm)
        if latent_dim is not None:
            self.latent_dim = latent_dim

    def predict(self, td: TensorDictBase) -> torch.Tensor:
        return self.perm[td["mode"]]


class RandomPosterior:
    def __init__(self, num_codes: int, seed: int = 0) -> None:
        self.num_codes = num_codes
        self.generator = torch.Generator().manual_seed(seed)

    def predict(self, td: TensorDictBase) -> torch.Tensor:
        return torch.randint(0, self.num_codes, td.batch_size, generator=self.generator)


@pytest.mark.parametrize("perm", [[0, 1, 2], [2, 0, 1], [1, 2, 0], [2, 1, 0]])
def test_posterior_accuracy_permuted_labels(demos, perm):
    acc, code_to_mode = posterior_accuracy(LabelPosterior(perm), demos)
    assert acc == 1.0
    for mode, code in enumerate(perm):
        assert code_to_mode[code] == mode


def test_posterior_accuracy_flat_and_more_codes_than_modes(demos):
    # 5 codes for 3 modes: codes 3 and 4 are never predicted and stay unmatched.
    acc, code_to_mode = posterior_accuracy(
        LabelPosterior([4, 0, 2], latent_dim=5), demos.reshape(-1)
    )
    assert acc == 1.0
    assert code_to_mode == [1, -1, 2, -1, 0]


def test_posterior_accuracy_fewer_codes_than_modes(demos):
    # Modes 0 and 1 collapse on code 0: at best 2 of 3 equally sized modes are right.
    acc, code_to_mode = posterior_accuracy(LabelPosterior([0, 0, 1]), demos)
    assert acc == pytest.approx(2 / 3)
    assert code_to_mode[1] == 2 and code_to_mode[0] in (0, 1)


def test_posterior_accuracy_random_is_chance(demos):
    acc, _ = posterior_accuracy(RandomPosterior(3), demos, num_codes=3)
    # Best matching of random predictions is slightly above 1/3 on 3072 pairs.
    assert 1 / 3 - 0.02 < acc < 1 / 3 + 0.05


def test_posterior_accuracy_real_posterior_and_errors(demos):
    q = make_posterior(observation_dim=10, action_dim=2, latent_dim=3)
    acc, code_to_mode = posterior_accuracy(q, demos)
    assert 0.0 <= acc <= 1.0 and len(code_to_mode) == 3
    with pytest.raises(KeyError, match="label"):
        posterior_accuracy(q, demos, mode_key="label")
    with pytest.raises(ValueError, match="outside"):
        posterior_accuracy(LabelPosterior([0, 1, 5]), demos, num_codes=3)
    with pytest.raises(TypeError, match="predict"):
        posterior_accuracy(object(), demos)


def test_match_codes_maximises_matched_counts():
    counts = np.array([[10, 0, 0], [9, 8, 0], [0, 0, 1]])
    # greedy on code 1 would take mode 0 (9); the best matching gives code 1 mode 1
    assert match_codes(counts) == [0, 1, 2]
    assert match_codes(np.zeros((0, 3), dtype=np.int64)) == []


def test_code_mode_metrics_from_assigned_modes():
    # code 0: 3 of 4 follow mode 2; code 1: all follow nothing; code 2: never run
    assigned = torch.tensor([2, 2, 2, 0, -1, -1])
    code = torch.tensor([0, 0, 0, 0, 1, 1])
    m = code_mode_metrics(assigned, code, num_codes=3, num_modes=3)
    assert m["code_to_mode"][0] == 2 and m["code_to_mode"][1] == -1
    assert m["code_share"] == [0.75, 0.0, None]
    assert m["code_consistency"] == pytest.approx(0.375)
    assert m["modes_reproduced"] == 1
    assert m["none_share"] == pytest.approx(1 / 3)
    assert m["code_counts"] == [[1, 0, 3], [0, 0, 0], [0, 0, 0]]
    assert m["trajectory_mode"] == assigned.tolist()
    with pytest.raises(ValueError, match=r"\[-1, 2\]"):
        code_mode_metrics(torch.tensor([3]), torch.tensor([0]), num_codes=1, num_modes=3)
    with pytest.raises(ValueError, match="n_traj"):
        code_mode_metrics(torch.tensor([0, 1]), torch.tensor([0]), num_codes=1, num_modes=3)

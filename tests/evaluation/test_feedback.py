"""Feedback diagnostics: a policy's response to a shifted input, a dataset's own feedback."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal

from infogail_trl.evaluation.feedback import (
    action_fit,
    action_input_correlation,
    code_averaged_action,
    input_response,
)


def _actor(gain: float) -> ProbabilisticActor:
    """loc = gain * aux[0] on the first action, 0 on the second; a TanhNormal as ours."""
    net = nn.Linear(3, 4)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.copy_(torch.tensor([0.0, 0.0, -3.0, -3.0]))
        net.weight[0, 0] = gain
    module = TensorDictModule(nn.Sequential(net, NormalParamExtractor()), ["aux"], ["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=False
    )


def test_input_response_measures_the_mean_action_change_of_one_input():
    states = TensorDict({"aux": 0.1 * torch.randn(256, 3)}, [256])
    up, down = input_response(_actor(-1.0), states, key="aux", index=0, shifts=[0.2, -0.2])
    assert up[0] < -0.15 and down[0] > 0.15  # feedback: more aux[0], less action
    assert abs(up[1]) < 1e-6  # the second action does not read aux[0]
    (ignored,) = input_response(_actor(-1.0), states, key="aux", index=1, shifts=[0.2])
    assert ignored.abs().max() < 1e-6
    assert states["aux"].abs().max() < 1.0  # the caller's states are left as they were


def test_within_group_correlation_finds_feedback_hidden_by_group_means():
    # each episode holds its own hidden target speed; the action corrects the deviation from it
    episodes = torch.arange(8).repeat_interleave(50)
    target = (episodes.float() * 3.0)[:, None]
    speed = target + torch.randn(400, 1, generator=torch.Generator().manual_seed(0))
    data = TensorDict(
        {"aux": speed, "action": -(speed - target) + target, "episode": episodes}, [400]
    )
    within = action_input_correlation(data, key="aux", index=0, group_key="episode")
    overall = action_input_correlation(data, key="aux", index=0)
    assert within < -0.95 and overall > 0.5


def test_errors_name_the_key_and_the_index():
    data = TensorDict({"aux": torch.randn(4, 3), "action": torch.zeros(4, 2)}, [4])
    with pytest.raises(KeyError, match="'speed'"):
        action_input_correlation(data, key="speed", index=0)
    with pytest.raises(IndexError, match="index 5"):
        input_response(_actor(1.0), data, key="aux", index=5, shifts=[1.0])
    with pytest.raises(ValueError, match="constant"):
        action_input_correlation(data, key="aux", index=0)


def test_action_fit_finds_a_bias_and_scores_the_fit():
    gen = torch.Generator().manual_seed(0)
    states = TensorDict({"aux": 0.3 * torch.randn(500, 3, generator=gen)}, [500])
    target = torch.stack([torch.tanh(-1.0 * states["aux"][:, 0]), torch.zeros(500)], -1)
    target[:, 1] += 0.05 * torch.randn(500, generator=gen)
    codes = torch.eye(2)  # the actor ignores its code: the average is its mean action
    mean = code_averaged_action(_actor(-1.0), states, code_key="code", codes=codes, batch_size=64)
    fit = action_fit(mean, target)
    assert fit["r2"][0] > 0.999 and abs(fit["mean_error"][0]) < 1e-6
    assert fit["r2"][1] < 0.01  # it predicts 0 for noise: no better than the mean
    biased = action_fit(mean + torch.tensor([-0.1, 0.0]), target)
    assert biased["mean_error"][0] == pytest.approx(-0.1, abs=1e-6) and biased["r2"][0] < 0.9
    assert "code" not in states.keys()  # the caller's states are left as they were


def test_action_fit_errors_name_the_shapes():
    with pytest.raises(ValueError, match=r"\(3, 2\) and target \(3, 1\)"):
        action_fit(torch.zeros(3, 2), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="num_codes"):
        code_averaged_action(_actor(1.0), TensorDict({}, [0]), code_key="c", codes=torch.eye(2)[0])

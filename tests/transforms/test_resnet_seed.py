"""ResNetFeatures' ``seed``: one random trunk in every process, the global RNG left alone."""

from __future__ import annotations

import torch

from infogail_trl.transforms import ResNetFeatures


def _trunk(**kwargs) -> ResNetFeatures:
    return ResNetFeatures(arch="resnet18", layer="layer1", weights=None, **kwargs)


def _same_params(a: ResNetFeatures, b: ResNetFeatures) -> bool:
    sa, sb = a.trunk.state_dict(), b.trunk.state_dict()
    assert sa.keys() == sb.keys()
    return all(torch.equal(sa[k], sb[k]) for k in sa)


def test_the_seed_fixes_the_trunk_and_leaves_the_global_rng():
    torch.manual_seed(123)
    state = torch.get_rng_state()
    a = _trunk(seed=5)
    assert torch.equal(torch.get_rng_state(), state)  # built from its own generator
    torch.manual_seed(456)  # another global state: the same trunk
    b, other = _trunk(seed=5), _trunk(seed=6)
    default = _trunk()
    assert _same_params(a, b) and not _same_params(a, other)
    assert a.weights_source == "random(seed=5)" and other.weights_source == "random(seed=6)"
    assert default.weights_source == "random(seed=0)" and _same_params(default, _trunk(seed=0))
    frames = torch.randint(0, 256, (2, 3, 32, 64), dtype=torch.uint8)
    assert torch.equal(a._featurize_tensor(frames), b._featurize_tensor(frames))


def test_seed_none_draws_from_the_global_rng():
    torch.manual_seed(0)
    state = torch.get_rng_state()
    a = _trunk(seed=None)
    assert not torch.equal(torch.get_rng_state(), state)  # the global generator was used
    assert a.weights_source == "random"
    torch.manual_seed(0)
    assert _same_params(a, _trunk(seed=None))  # reproducible through torch.manual_seed
    assert not _same_params(a, _trunk(seed=None))
    features = a._featurize_tensor(torch.zeros(1, 3, 32, 64, dtype=torch.uint8))
    assert features.shape == (1, 64, 8, 16) and torch.isfinite(features).all()

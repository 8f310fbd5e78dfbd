"""demo_content_sha256: the same episodes give the same digest whatever the metadata; any other
episode, step or value gives another; a damaged file raises naming it."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from infogail_trl.data import DemoFormatError, DemoWriter, demo_content_sha256
from infogail_trl.data.feature_cache import file_sha256


def _episode(value: float, length: int = 5) -> TensorDict:
    return TensorDict(
        observation=torch.arange(length * 3, dtype=torch.float32).reshape(length, 3) + value,
        action=torch.full((length, 2), value),
        mode=torch.zeros(length, dtype=torch.long),
        batch_size=[length],
    )


def _write(path, episodes, **metadata):
    with DemoWriter(path, metadata={"env_id": "test", **metadata}) as writer:
        for episode in episodes:
            writer.write_episode(episode)
    return path


def test_metadata_changes_the_bytes_but_not_the_content_digest(tmp_path):
    a = _write(tmp_path / "a.mcap", [_episode(0.0), _episode(1.0)], seed=0)
    b = _write(tmp_path / "b.mcap", [_episode(0.0), _episode(1.0)], seed=0, recorder={"x": 1})
    assert file_sha256(a) != file_sha256(b)
    assert demo_content_sha256(a) == demo_content_sha256(b)


@pytest.mark.parametrize(
    "episodes",
    [
        [_episode(0.0), _episode(2.0)],  # one value differs
        [_episode(0.0)],  # an episode fewer
        [_episode(0.0), _episode(1.0, length=4)],  # a step fewer
        [_episode(1.0), _episode(0.0)],  # the same episodes, another order
    ],
)
def test_other_data_gives_another_digest(tmp_path, episodes):
    reference = _write(tmp_path / "ref.mcap", [_episode(0.0), _episode(1.0)])
    other = _write(tmp_path / "other.mcap", episodes)
    assert demo_content_sha256(other) != demo_content_sha256(reference)


def test_a_damaged_file_raises_naming_it(tmp_path):
    path = _write(tmp_path / "d.mcap", [_episode(0.0), _episode(1.0)])
    data = bytearray(path.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = b"\xff" * 64
    path.write_bytes(bytes(data))
    with pytest.raises(DemoFormatError, match="d.mcap"):
        demo_content_sha256(path)
    with pytest.raises(FileNotFoundError):
        demo_content_sha256(tmp_path / "absent.mcap")

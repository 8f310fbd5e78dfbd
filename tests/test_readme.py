"""The README's Python examples run as written, and its shell commands name real config options."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", README.read_text(), flags=re.S)


@pytest.mark.parametrize("index", range(len(_blocks("python"))))
def test_python_examples_run(index):
    namespace: dict = {}
    exec(compile(_blocks("python")[index], f"README.md python block {index}", "exec"), namespace)
    env = namespace.get("env")
    if env is not None:  # the transform example: specs hold, the reward is the sum of terms
        check_env_specs(env)
        rollout = env.rollout(4)
        terms = rollout["next", "reward_terms"]
        total = sum(terms[k] for k in ("critic", "info"))
        torch.testing.assert_close(rollout["next", "reward"], total)


def test_train_commands_use_known_config_groups():
    from hydra import compose, initialize_config_dir

    from infogail_trl.cli.train import CONFIG_DIR

    lines = [
        line.split("#")[0].split()
        for block in _blocks("bash")
        for line in block.splitlines()
        if line.strip().startswith("infogail-train")
    ]
    assert lines, "the README has no infogail-train command"
    for words in lines:
        overrides = [w for w in words[1:] if "=" in w and not w.startswith("resume=")]
        overrides = [w for w in overrides if "..." not in w and not w.startswith("-")]
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            compose("config", overrides=overrides)  # an unknown group or key raises here

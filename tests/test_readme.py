"""The README and the pages it links (docs/*.md, docs/experiments/*.md): the README's Python
examples run as written, the pages' shell commands name real config options, and every relative
link reaches a file of the repository and every ``#anchor`` a heading of its page."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [
    README,
    *sorted((ROOT / "docs").glob("*.md")),
    *sorted((ROOT / "docs/experiments").glob("*.md")),
]


def _blocks(language: str, page: Path = README) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", page.read_text(), flags=re.S)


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


def _train_commands(page: Path) -> list[list[str]]:
    """The ``infogail-train`` command lines of ``page``'s bash blocks, continuations joined."""
    commands = []
    for block in _blocks("bash", page):
        for line in block.replace("\\\n", " ").splitlines():
            words = line.split("#")[0].split()
            if words and words[0].removeprefix(".venv/bin/") == "infogail-train":
                commands.append(words)
    return commands


def test_readme_shows_train_commands():
    assert _train_commands(README), "the README has no infogail-train command"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_train_commands_use_known_config_groups(page):
    from infogail_trl.experiment import compose_config

    lines = _train_commands(page)
    for words in lines:
        sweep = "-m" in words or "--multirun" in words
        words = [w.strip("'\"") for w in words[1:]]
        if sweep:  # a multirun's sweep k=a,b composes as its first job, k=a
            words = [w.split(",")[0] if "=" in w and "[" not in w else w for w in words]
        overrides = [w for w in words if "=" in w and not w.startswith(("resume=", "-", "["))]
        overrides = [w for w in overrides if not any(p in w for p in ("...", "<", "$"))]
        compose_config(*overrides)  # an unknown group or key raises here


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"```.*?```", flags=re.S)


def anchors(page: Path) -> set[str]:
    """GitHub's heading anchors of ``page``: lower case, punctuation dropped, spaces as hyphens.

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "a.md"
        >>> _ = p.write_text("# D's weight 1.0 (`wgan=gp`)\\n## Notes\\n## Notes\\n")
        >>> sorted(anchors(p))
        ['ds-weight-10-wgangp', 'notes', 'notes-1']
    """
    seen: dict[str, int] = {}
    out = set()
    for line in FENCE.sub("", page.read_text()).splitlines():
        match = re.match(r"#{1,6} (.*)", line)
        if not match:
            continue
        slug = re.sub(r"[^\w\- ]", "", match.group(1).strip().lower()).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        out.add(slug if count == 0 else f"{slug}-{count}")
    return out


def relative_links(page: Path) -> list[str]:
    text = FENCE.sub("", page.read_text())
    return [t for t in LINK.findall(text) if not re.match(r"[a-z]+:", t)]


def test_the_pages_exist():
    names = {p.relative_to(ROOT).as_posix() for p in PAGES}
    assert {"README.md", "docs/experiments/visual.md", "docs/experiments/traffic.md"} <= names


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(page):
    broken = []
    for target in relative_links(page):
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(f"{target}: no file {file}")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file):
            broken.append(f"{target}: no heading with anchor #{anchor} in {file.name}")
    assert not broken, f"{page.relative_to(ROOT)}: " + "; ".join(broken)

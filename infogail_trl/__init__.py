"""infogail-trl: InfoGAIL (Li, Song & Ermon, NeurIPS 2017) as modular TorchRL components.

Subpackages: ``tasks`` (one module per task), ``envs``, ``experts``, ``transforms``, ``modules``,
``objectives``, ``data``, ``evaluation``; modules: ``trainer``, ``collectors``, ``experiment``.
``load_run(run_dir)`` rebuilds a trained run.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

__all__ = ["__version__", "load_run"]


def __getattr__(name: str) -> Any:
    # Lazy: `import infogail_trl` stays cheap; load_run pulls in torch, torchrl and hydra.
    if name == "load_run":
        from infogail_trl.experiment import load_run

        return load_run
    raise AttributeError(f"module 'infogail_trl' has no attribute {name!r}")

"""infogail-trl: InfoGAIL (Li, Song & Ermon, NeurIPS 2017) as modular TorchRL components."""

__version__ = "0.1.0"

__all__ = ["__version__"]

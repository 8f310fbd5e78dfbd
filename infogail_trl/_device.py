"""``resolve_device``: a config's device string (``auto|cpu|cuda[:N]``) as a ``torch.device``."""

from __future__ import annotations

import torch

__all__ = ["DEVICE_CHOICES", "resolve_device"]

DEVICE_CHOICES = ("auto", "cpu", "cuda", "cuda:N")


def resolve_device(spec: str | torch.device | None = "auto") -> torch.device:
    """The ``torch.device`` of ``spec``: ``"auto"`` (or None) is CUDA when available, else CPU.

    ``"cpu"``, ``"cuda"`` (the current CUDA device) and ``"cuda:N"`` are accepted; anything else,
    or a CUDA device that this machine does not have, is an error that says what is available.

    Example:
        >>> from infogail_trl._device import resolve_device
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device("auto").type in ("cpu", "cuda")
        True
    """
    if spec is None or (isinstance(spec, str) and spec.strip().lower() == "auto"):
        if torch.cuda.is_available():
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("cpu")
    try:
        device = torch.device(spec.strip() if isinstance(spec, str) else spec)
    except (RuntimeError, TypeError) as err:
        raise ValueError(
            f"resolve_device: unknown device {spec!r}; expected one of {DEVICE_CHOICES}"
        ) from err
    if device.type == "cpu":
        return torch.device("cpu")
    if device.type != "cuda":
        raise ValueError(
            f"resolve_device: unsupported device {spec!r}; expected one of {DEVICE_CHOICES}"
        )
    if not torch.cuda.is_available():
        raise RuntimeError(
            f"resolve_device: device {spec!r} asked for, but CUDA is not available here "
            "(torch.cuda.is_available() is False); use device=auto or device=cpu"
        )
    count = torch.cuda.device_count()
    index = torch.cuda.current_device() if device.index is None else device.index
    if not 0 <= index < count:
        raise RuntimeError(
            f"resolve_device: device {spec!r} asked for, but this machine has {count} CUDA "
            f"device(s): cuda:0 .. cuda:{count - 1}"
        )
    return torch.device("cuda", index)

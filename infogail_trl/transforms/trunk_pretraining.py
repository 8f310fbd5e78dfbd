"""Self-supervised pre-training of a ResNet trunk on unlabeled frames: offline trunk weights.

Where torchvision's ImageNet weights cannot be downloaded, :class:`ResNetFeatures` can load a
trunk pre-trained here on the demonstrations' own frames with SimCLR (Chen et al. 2020): two
augmented views of each frame, a projection head, and the NT-Xent loss that pulls the two views
together and pushes the other frames of the batch away. Labels are never read.

Augmentations suited to top-down, world-aligned driving frames (the ego drawn at a fixed place):
a random resized crop close to the frame's aspect (small shifts and zooms), colour jitter and
random grayscale. No flips: a vertical flip swaps the top and bottom lanes, i.e. it maps a left
pass onto a right pass (and the inner lane of the curve onto the outer side), so the features would
be trained to be blind to exactly the mode the posterior must recognise; a horizontal flip reverses
the direction of travel (the lead car ahead becomes a car behind, the phase of the pass is lost)
and gives frames the environments never produce. No rotation either (the view is world-aligned).

The result is a state dict of the trunk's entries of a torchvision ResNet (``conv1``, ``bn1``,
``layer1``... up to the cut), which ``ResNetFeatures(weights=path)`` loads. From the command line
(reads only ``pixels`` of the demonstration files; writes ``trunk.pt`` and ``trunk.pt.json``, the
settings it was trained with)::

    python -m infogail_trl.transforms.trunk_pretraining --demos data/demos/pass.mcap \\
        --arch resnet18 --layer layer3 --resize 55 100 --epochs 4 --out trunk.pt
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.transforms import v2

from infogail_trl._atomic import atomic_write, atomic_write_text
from infogail_trl.transforms.resnet_features import (
    _ARCHS,
    _LAYERS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    _build_trunk,
)

__all__ = ["METHODS", "driving_augmentation", "main", "nt_xent_loss", "pretrain_trunk"]

#: Self-supervised objectives :func:`pretrain_trunk` knows.
METHODS = ("simclr",)


def nt_xent_loss(z1: torch.Tensor, z2: torch.Tensor, *, temperature: float = 0.5) -> torch.Tensor:
    """SimCLR's NT-Xent loss of two batches of embeddings ``[n, d]``: row i of each is a pair.

    Each of the ``2n`` embeddings must pick its partner among the other ``2n - 1`` by cosine
    similarity / ``temperature`` (a cross-entropy, averaged over all ``2n``).

    Example:
        >>> import torch
        >>> z = torch.randn(8, 4, generator=torch.Generator().manual_seed(0))
        >>> bool(nt_xent_loss(z, z) < nt_xent_loss(z, z.roll(1, 0)))
        True
    """
    if z1.ndim != 2 or z1.shape != z2.shape or z1.shape[0] < 2:
        raise ValueError(
            f"nt_xent_loss: expected two [n, d] batches of the same shape with n >= 2, got "
            f"{tuple(z1.shape)} and {tuple(z2.shape)}"
        )
    if temperature <= 0:
        raise ValueError(f"nt_xent_loss: temperature must be > 0, got {temperature!r}")
    n = z1.shape[0]
    z = F.normalize(torch.cat([z1, z2]), dim=1)
    logits = (z @ z.T) / temperature
    logits.fill_diagonal_(float("-inf"))  # an embedding is not its own partner
    partner = torch.cat([torch.arange(n, 2 * n), torch.arange(n)]).to(z.device)
    return F.cross_entropy(logits, partner)


def driving_augmentation(
    size: Sequence[int],
    *,
    crop_scale: tuple[float, float] = (0.6, 1.0),
    jitter: float = 0.4,
    grayscale: float = 0.2,
) -> nn.Module:
    """SimCLR's augmentations for top-down driving frames ``float [3, H, W]`` in [0, 1], no flips.

    A random resized crop of ``crop_scale`` of the area with the frame's aspect (+-10 %) back to
    ``size``, colour jitter (brightness, contrast, saturation ``jitter``, hue ``jitter / 4``)
    with probability 0.8, and grayscale with probability ``grayscale`` (torchvision ``v2``; the
    module docstring says why flips are left out).

    Example:
        >>> import torch
        >>> aug = driving_augmentation((20, 36))
        >>> aug(torch.rand(3, 20, 36)).shape
        torch.Size([3, 20, 36])
    """
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"driving_augmentation: size must be (H, W) > 0, got {tuple(size)!r}")
    h, w = int(size[0]), int(size[1])
    aspect = w / h
    return v2.Compose(
        [
            v2.RandomResizedCrop(
                (h, w), scale=crop_scale, ratio=(0.9 * aspect, 1.1 * aspect), antialias=True
            ),
            v2.RandomApply([v2.ColorJitter(jitter, jitter, jitter, jitter / 4)], p=0.8),
            v2.RandomGrayscale(p=grayscale),
        ]
    )


def _check_frames(frames: torch.Tensor) -> None:
    if not isinstance(frames, torch.Tensor) or frames.dtype != torch.uint8:
        raise TypeError(
            "pretrain_trunk: frames must be a uint8 tensor [N, 3, H, W], got "
            f"{getattr(frames, 'dtype', type(frames).__name__)}"
        )
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(
            f"pretrain_trunk: frames must have shape [N, 3, H, W], got {tuple(frames.shape)}"
        )
    if frames.shape[0] < 2:
        raise ValueError(f"pretrain_trunk: need at least 2 frames, got {frames.shape[0]}")


def _resized(
    frames: torch.Tensor, resize: tuple[int, int] | None, chunk: int = 512
) -> torch.Tensor:
    """``uint8 [N, 3, H, W]`` resized as ResNetFeatures resizes (bilinear, antialiased), uint8."""
    if resize is None or tuple(frames.shape[-2:]) == tuple(resize):
        return frames.contiguous()
    out = torch.empty((frames.shape[0], 3, *resize), dtype=torch.uint8)
    for start in range(0, frames.shape[0], chunk):
        x = frames[start : start + chunk].float().div_(255.0)
        x = F.interpolate(x, size=resize, mode="bilinear", align_corners=False, antialias=True)
        out[start : start + chunk] = x.mul_(255.0).round_().clamp_(0, 255).to(torch.uint8)
    return out


def pretrain_trunk(
    frames: torch.Tensor,
    *,
    arch: str = "resnet18",
    layer: str = "layer3",
    method: str = "simclr",
    epochs: int = 10,
    batch_size: int = 128,
    lr: float = 1e-3,
    weight_decay: float = 1e-6,
    temperature: float = 0.5,
    projection_dim: int = 128,
    max_steps: int | None = None,
    seed: int = 0,
    resize: tuple[int, int] | None = None,
    augmentation: nn.Module | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> OrderedDict[str, torch.Tensor]:
    """Pre-trains a torchvision ResNet cut after ``layer`` on unlabeled frames; its state dict.

    Frames are resized to ``resize`` (as :class:`ResNetFeatures` does), augmented twice
    (``augmentation``, default :func:`driving_augmentation`), normalised with the ImageNet mean
    and std (the normalisation :class:`ResNetFeatures` applies, so the BatchNorm statistics
    learnt here fit its inputs), passed through the trunk, global-average pooled and projected
    by a two-layer head; the NT-Xent loss of the two views is minimised with Adam and a cosine
    schedule for ``epochs`` passes over the frames in batches of ``batch_size`` (an incomplete
    last batch is dropped), or ``max_steps`` optimiser steps if that is fewer. The head is
    discarded. Seeded: the same call gives the same weights on the same machine and thread
    count; the global torch generator is left as it was.

    Args:
        frames: ``uint8 [N, 3, H, W]`` unlabeled frames.

    Keyword Args:
        arch, layer: the trunk, as :class:`ResNetFeatures` names it.
        method: the objective; only ``"simclr"``.
        callback: called as ``callback(step, loss)`` after each optimiser step.

    Returns:
        The trunk's entries of a torchvision ``arch`` state dict (CPU tensors), for
        ``torch.save`` and ``ResNetFeatures(arch=arch, layer=layer, weights=path)`` (or an
        earlier cut).

    Example:
        >>> import torch
        >>> frames = torch.randint(0, 256, (8, 3, 24, 40), dtype=torch.uint8)
        >>> sd = pretrain_trunk(frames, layer="layer1", epochs=1, batch_size=4)
        >>> sorted({k.split(".")[0] for k in sd})
        ['bn1', 'conv1', 'layer1']
    """
    if arch not in _ARCHS:
        raise ValueError(f"pretrain_trunk: unknown arch {arch!r}; valid choices: {_ARCHS}")
    if layer not in _LAYERS:
        raise ValueError(f"pretrain_trunk: unknown layer {layer!r}; valid choices: {_LAYERS}")
    if method not in METHODS:
        raise ValueError(f"pretrain_trunk: unknown method {method!r}; valid choices: {METHODS}")
    _check_frames(frames)
    if epochs < 1 or batch_size < 2 or lr <= 0 or (max_steps is not None and max_steps < 1):
        raise ValueError(
            "pretrain_trunk: epochs >= 1, batch_size >= 2, lr > 0 and max_steps >= 1 (or None) "
            f"are required, got epochs={epochs}, batch_size={batch_size}, lr={lr}, "
            f"max_steps={max_steps}"
        )
    if resize is not None:
        if len(resize) != 2 or min(resize) < 1:
            raise ValueError(f"pretrain_trunk: resize must be (H, W) > 0, got {resize!r}")
        resize = (int(resize[0]), int(resize[1]))
    images = _resized(frames, resize)
    batch_size = min(batch_size, images.shape[0])
    augment = augmentation or driving_augmentation(images.shape[-2:])
    loc = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    scale = torch.tensor(IMAGENET_STD).view(3, 1, 1)

    def views(batch: torch.Tensor) -> torch.Tensor:
        x = batch.float().div_(255.0)
        both = torch.stack([augment(img) for img in x] + [augment(img) for img in x])
        return ((both - loc) / scale).contiguous()

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        trunk, _ = _build_trunk(arch, layer, None, seed=seed)
        with torch.no_grad():
            width = trunk(torch.zeros(2, 3, *images.shape[-2:])).shape[1]
        head = nn.Sequential(
            nn.Linear(width, width), nn.ReLU(inplace=True), nn.Linear(width, projection_dim)
        )
        params = [*trunk.parameters(), *head.parameters()]
        optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
        per_epoch = images.shape[0] // batch_size
        total = epochs * per_epoch if max_steps is None else min(max_steps, epochs * per_epoch)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, total)
        trunk.train()
        head.train()
        step = 0
        while step < total:
            order = torch.randperm(images.shape[0])
            for i in range(min(per_epoch, total - step)):
                x = views(images[order[i * batch_size : (i + 1) * batch_size]])
                h = trunk(x)
                if h.ndim == 4:
                    h = h.mean(dim=(2, 3))
                z = head(h)
                loss = nt_xent_loss(*z.chunk(2), temperature=temperature)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                schedule.step()
                step += 1
                if callback is not None:
                    callback(step, loss.item())
    return OrderedDict((k, v.detach().cpu().clone()) for k, v in trunk.state_dict().items())


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m infogail_trl.transforms.trunk_pretraining",
        description="Pre-train a ResNet trunk with SimCLR on the unlabeled frames of "
        "demonstration files (only their pixels are read) and write a state dict that "
        "ResNetFeatures(weights=OUT) loads, plus OUT.json with the settings.",
    )
    parser.add_argument("--demos", nargs="+", required=True, help="demonstration .mcap files")
    parser.add_argument("--key", default="pixels", help="frame key (default: pixels)")
    parser.add_argument("--arch", choices=_ARCHS, default="resnet18")
    parser.add_argument("--layer", choices=_LAYERS, default="layer3")
    parser.add_argument("--method", choices=METHODS, default="simclr")
    parser.add_argument("--resize", type=int, nargs=2, metavar=("H", "W"), default=None)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--max-steps", type=int, default=None, help="cap on optimiser steps")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--temperature", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log-every", type=int, default=10, help="steps between losses")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    parser.add_argument("--out", required=True, help="state-dict file to write")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (1 with a message when the demos have no frames)."""
    from infogail_trl.data import DemoFormatError, load_demos

    args = _parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    prog = "trunk_pretraining"
    try:
        frames = load_demos(args.demos, keys=[args.key])[args.key]
    except (FileNotFoundError, DemoFormatError) as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 1
    if frames.dtype != torch.uint8 or frames.ndim != 4 or frames.shape[1] != 3:
        print(
            f"{prog}: error: key {args.key!r} of {args.demos} holds {frames.dtype} "
            f"{tuple(frames.shape)}; expected uint8 frames [N, 3, H, W]",
            file=sys.stderr,
        )
        return 1
    losses: list[float] = []

    def log(step: int, loss: float) -> None:
        losses.append(loss)
        if args.log_every and step % args.log_every == 0:
            print(f"{prog}: step {step} loss {loss:.4f}", file=sys.stderr, flush=True)

    start, cpu_start = time.perf_counter(), time.process_time()
    state_dict = pretrain_trunk(
        frames,
        arch=args.arch,
        layer=args.layer,
        method=args.method,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        temperature=args.temperature,
        max_steps=args.max_steps,
        seed=args.seed,
        resize=tuple(args.resize) if args.resize else None,
        callback=log,
    )
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    buffer = io.BytesIO()
    torch.save(state_dict, buffer)
    out = atomic_write(args.out, lambda f: f.write(buffer.getvalue()))
    tail = max(1, math.ceil(len(losses) / 10))
    info = {
        "weights": str(out),
        "method": args.method,
        "arch": args.arch,
        "layer": args.layer,
        "resize": args.resize,
        "demos": [str(Path(p)) for p in args.demos],
        "key": args.key,
        "frames": int(frames.shape[0]),
        "frame_shape": list(frames.shape[1:]),
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "max_steps": args.max_steps,
        "lr": args.lr,
        "temperature": args.temperature,
        "seed": args.seed,
        "threads": args.threads,
        "steps": len(losses),
        "loss_first": round(sum(losses[:tail]) / tail, 4) if losses else None,
        "loss_last": round(sum(losses[-tail:]) / tail, 4) if losses else None,
        "seconds": round(seconds, 1),
        "cpu_seconds": round(cpu_seconds, 1),
        "torch": torch.__version__,
    }
    atomic_write_text(f"{out}.json", json.dumps(info, indent=2) + "\n")
    print(
        f"wrote {out} ({args.arch} up to {args.layer}, {args.method}, {info['frames']} frames, "
        f"{len(losses)} steps, loss {info['loss_first']} -> {info['loss_last']}, "
        f"{seconds:.0f} s, {cpu_seconds:.0f} s CPU)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

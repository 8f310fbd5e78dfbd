"""What the visual policy costs on a CPU: frozen ResNet trunks, then the authors' policy on them.

Table 1, one row per candidate trunk (arch, cut layer, frame size) on the driving frame (uint8
110x200): milliseconds per frame through :class:`~infogail_trl.transforms.ResNetFeatures` at
batch 2 (one rollout step of 2 envs) and batch 256 (featurising demonstrations). Then, on the
feature map the trunk gives, the authors' policy (``configs/model/visual.yaml``, built by
``build_networks``), in ms per sample: forward at batch 2 (acting), forward+backward at batch 512,
one TRPO step (``configs/policy_opt/trpo.yaml``: 10 CG iterations on full-batch Fisher-vector
products, 10 backtracks) at batch ``--trpo-batch``. ``per env frame`` is what one collected
frame costs the features and the policy in training:
``features(b2) + act(b2) + TRPO + value_epochs x forward+backward`` (V has pi's trunk and
size, so its epoch costs about pi's forward+backward).

Table 2: the same policy measurements with narrower convolutions (``--widths``, the two convs of
pi and V) on the feature maps of ``--narrow`` trunks: what a ``cpu`` profile can afford.

Each cell reads ``CPU(1 thread) / wall(1 thread) / wall(2 threads)``: the process CPU time with
one thread is what the work costs an otherwise idle core (this machine's 2 cores are shared, so
its wall times grow with the load printed below). Random weights (``weights=None``: no internet
here; the time does not depend on them).

    nice -n 10 .venv/bin/python bench/features.py --out features.json
    nice -n 10 .venv/bin/python bench/features.py --quick --threads 1 --reps 1 --seconds 0

The first call of every measurement is a warm-up; the figure is the median of the next calls
(at least ``--reps`` and ``--seconds`` of them), or the warm-up alone when it took longer than
``--seconds``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from types import SimpleNamespace

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from infogail_trl.experiment import build_networks, compose_config
from infogail_trl.objectives.trpo import TRPOLoss, trpo_step
from infogail_trl.tasks import TaskInputs
from infogail_trl.transforms.resnet_features import ResNetFeatures

FRAME = (3, 110, 200)  # the driving task's `pixels` (C, H, W)
HALF, QUARTER = (55, 100), (28, 50)
AUX_DIM, LATENT_DIM, ACTION_DIM, SMALL = 6, 2, 2, (3, 50, 50)


@dataclass(frozen=True)
class Trunk:
    """One candidate: a torchvision ResNet cut after ``layer``, on frames resized to ``resize``."""

    arch: str
    layer: str
    resize: tuple[int, int] | None = None

    @property
    def name(self) -> str:
        if self.resize is None:
            return f"{self.arch} {self.layer} full {FRAME[1]}x{FRAME[2]}"
        label = {HALF: "half", QUARTER: "quarter"}.get(self.resize, "resized")
        return f"{self.arch} {self.layer} {label} {self.resize[0]}x{self.resize[1]}"


CANDIDATES = (
    Trunk("resnet50", "layer3"),  # the authors' 1024x7x13: the `faithful` profile
    Trunk("resnet34", "layer3"),
    Trunk("resnet18", "layer3"),
    Trunk("resnet18", "layer2"),
    Trunk("resnet18", "layer3", HALF),
    Trunk("resnet18", "layer2", HALF),
    Trunk("resnet18", "layer1", HALF),
    Trunk("resnet18", "layer1", QUARTER),
)

#: One measurement: ``{"cpu1": ms, "wall1": ms, "wall2": ms}`` (the keys measured).
Cell = dict[str, float]


@dataclass
class PolicyCost:
    """The authors' policy (convs ``channels``) on one feature map, ms per sample."""

    channels: list[int]
    params: int
    act_b2: Cell = field(default_factory=dict)
    fwd_bwd_b512: Cell = field(default_factory=dict)
    trpo: Cell = field(default_factory=dict)

    def per_env_frame(self, key: str, features_b2: Cell, value_epochs: int) -> float | None:
        """ms of features + policy per collected frame (see the module's docstring)."""
        parts = (features_b2, self.act_b2, self.trpo, self.fwd_bwd_b512)
        if any(key not in p for p in parts):
            return None
        return (
            features_b2[key]
            + self.act_b2[key]
            + self.trpo[key]
            + value_epochs * self.fwd_bwd_b512[key]
        )


@dataclass
class Row:
    """The measurements of one trunk (ms per frame) and of the policies on its features."""

    trunk: str
    feature_shape: list[int]
    features_b2: Cell = field(default_factory=dict)
    features_b256: Cell = field(default_factory=dict)
    policies: list[PolicyCost] = field(default_factory=list)
    note: str = ""


def timed(fn: Callable[[], object], *, reps: int = 3, seconds: float = 1.0) -> tuple[float, float]:
    """Median ``(wall, process CPU)`` seconds of ``fn()`` (warm-up first; see the docstring).

    Example:
        >>> wall, cpu = timed(lambda: sum(range(10)), reps=3, seconds=0.0)
        >>> wall < 0.01 and cpu < 0.01
        True
    """
    wall0, cpu0 = time.perf_counter(), time.process_time()
    fn()
    warmup = (time.perf_counter() - wall0, time.process_time() - cpu0)
    if warmup[0] > seconds:
        return warmup
    walls: list[float] = []
    cpus: list[float] = []
    begin = time.perf_counter()
    while len(walls) < reps or time.perf_counter() - begin < seconds:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - wall0)
        cpus.append(time.process_time() - cpu0)
    return statistics.median(walls), statistics.median(cpus)


def measure_cell(
    fn: Callable[[], object], *, per: int, threads: list[int], reps: int, seconds: float
) -> Cell:
    """ms per item (``per`` items a call): CPU and wall with 1 thread, wall with each other."""
    cell: Cell = {}
    for n in threads:
        torch.set_num_threads(n)
        wall, cpu = timed(fn, reps=reps, seconds=seconds)
        cell[f"wall{n}"] = 1e3 * wall / per
        if n == 1:
            cell["cpu1"] = 1e3 * cpu / per
    torch.set_num_threads(1)
    return cell


def visual_networks(feature_shape: tuple[int, ...], channels: list[int] | None = None):
    """The ``model=visual`` networks on ``feature_shape`` (pi's and V's convs ``channels``) and
    the run's trainer options."""
    overrides = ["model=visual", f"latent.dim={LATENT_DIM}", "data_root=."]
    if channels is not None:
        overrides.append(f"model.conv_channels=[{','.join(map(str, channels))}]")
    cfg = compose_config(*overrides)
    task = SimpleNamespace(  # build_networks reads only a task's inputs
        inputs=TaskInputs(
            action_dim=ACTION_DIM,
            observation_shape=feature_shape,
            observation_key="features",
            aux_dim=AUX_DIM,
            critic_observation_key="pixels_small",
            critic_observation_shape=SMALL,
        )
    )
    return build_networks(cfg, task=task), cfg.trainer


def policy_batch(policy: torch.nn.Module, feature_shape: tuple[int, ...], n: int) -> TensorDict:
    """``n`` sampled steps on random features, with the keys a TRPO step reads."""
    td = TensorDict(
        features=torch.randn(n, *feature_shape),
        aux=torch.randn(n, AUX_DIM),
        latent=torch.eye(LATENT_DIM)[torch.arange(n) % LATENT_DIM],
        batch_size=[n],
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = policy(td)
    td["advantage"] = torch.randn(n, 1)
    return td


def measure_policy(
    feature_shape: tuple[int, ...],
    channels: list[int] | None,
    *,
    threads: list[int],
    reps: int,
    seconds: float,
    trpo_batch: int,
) -> PolicyCost:
    """Acting, forward+backward and a TRPO step of the visual policy on ``feature_shape``."""
    nets, t = visual_networks(feature_shape, channels)
    policy = nets.policy
    body = policy.module[0].module.body
    convs = [m.out_channels for m in body.trunk.modules() if isinstance(m, torch.nn.Conv2d)]
    cost = PolicyCost(channels=convs, params=sum(p.numel() for p in policy.parameters()))
    small, big = policy_batch(policy, feature_shape, 2), policy_batch(policy, feature_shape, 512)
    trpo_td = big[:trpo_batch].clone()
    kw = {"threads": threads, "reps": reps, "seconds": seconds}

    def act() -> None:
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            policy(small.select("features", "aux", "latent"))

    def fwd_bwd() -> None:
        policy.zero_grad(set_to_none=True)
        policy.get_dist(big).log_prob(big["action"]).mean().backward()

    loss = TRPOLoss(policy)
    step = {"max_kl": float(t.max_kl), "damping": float(t.cg_damping), "cg_iters": int(t.cg_iters)}
    cost.act_b2 = measure_cell(act, per=2, **kw)
    cost.fwd_bwd_b512 = measure_cell(fwd_bwd, per=512, **kw)
    if trpo_batch:
        cost.trpo = measure_cell(
            lambda: trpo_step(loss, trpo_td.clone(), **step), per=trpo_batch, **kw
        )
    return cost


def measure(
    trunk: Trunk,
    *,
    threads: list[int],
    reps: int,
    seconds: float,
    widths: list[int] | None,
    trpo_batch: int,
) -> Row:
    """The trunk's feature costs, then the policy's on its features (``widths``: narrower
    policies too)."""
    features = ResNetFeatures(arch=trunk.arch, layer=trunk.layer, weights=None, resize=trunk.resize)
    shape = tuple(features.feature_shape(FRAME))
    row = Row(trunk=trunk.name, feature_shape=list(shape))
    kw = {"threads": threads, "reps": reps, "seconds": seconds}
    for n, attr in ((2, "features_b2"), (256, "features_b256")):
        td = TensorDict(
            pixels=torch.randint(0, 256, (n, *FRAME), dtype=torch.uint8), batch_size=[n]
        )
        setattr(row, attr, measure_cell(lambda td=td: features(td.clone()), per=n, **kw))
    for channels in [None, *([[w, w] for w in widths] if widths else [])]:
        try:
            row.policies.append(measure_policy(shape, channels, trpo_batch=trpo_batch, **kw))
        except ValueError as err:  # a map too small for the authors' two convolutions
            row.note = f"no policy: {err}"
            break
    return row


def _cell(cell: Cell, threads: list[int]) -> str:
    keys = (
        ["cpu1", "wall1", *(f"wall{t}" for t in threads if t != 1)]
        if 1 in threads
        else [f"wall{t}" for t in threads]
    )
    return " / ".join(f"{cell[k]:.2f}" if k in cell else "-" for k in keys)


def tables(rows: list[Row], *, threads: list[int], value_epochs: int) -> str:
    """Markdown tables: the trunks with the authors' policy, then the narrower policies."""
    key = "cpu1" if 1 in threads else f"wall{threads[0]}"
    head = (
        "| trunk (weights=None) | feature map | features b2 | features b256 | pi convs | pi params "
        f"| act b2 | fwd+bwd b512 | TRPO step | per env frame ({key}, +{value_epochs} V epochs) |"
    )
    first, narrow = [head, "|" + "---|" * 10], [head, "|" + "---|" * 10]
    for r in rows:
        for i, p in enumerate(r.policies or [None]):
            cells = [
                r.trunk,
                "x".join(map(str, r.feature_shape)),
                _cell(r.features_b2, threads),
                _cell(r.features_b256, threads),
            ]
            if p is None:
                cells += ["-"] * 6
            else:
                per_frame = p.per_env_frame(key, r.features_b2, value_epochs)
                cells += [
                    "-".join(map(str, p.channels)),
                    f"{p.params:,}",
                    _cell(p.act_b2, threads),
                    _cell(p.fwd_bwd_b512, threads),
                    _cell(p.trpo, threads),
                    "-" if per_frame is None else f"**{per_frame:.1f}**",
                ]
            (first if i == 0 else narrow).append("| " + " | ".join(cells) + " |")
    notes = [f"- {r.trunk}: {r.note}" for r in rows if r.note]
    order = "CPU(1 thread) / wall(1 thread)" if 1 in threads else "wall"
    others = [f"wall({t} threads)" for t in threads if t != 1]
    units = f"ms per frame (features) or per sample (policy); cells: {' / '.join([order, *others])}"
    out = ["Trunks and the authors' policy:", "", *first, "", units, *notes]
    if len(narrow) > 2:
        out += ["", "Narrower policy convolutions (pi and V):", "", *narrow]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--reps", type=int, default=3, help="least timed calls per figure")
    parser.add_argument("--seconds", type=float, default=2.0, help="least timed seconds")
    parser.add_argument("--quick", action="store_true", help="resnet18 candidates only")
    parser.add_argument("--only", nargs="*", help="these candidates (names as in the table)")
    parser.add_argument(
        "--trpo-batch", type=int, default=200, help="0: no TRPO step (200: one pass iteration)"
    )
    parser.add_argument(
        "--widths",
        type=int,
        nargs="*",
        default=[64, 32],
        help="narrower policy convs measured on the --narrow trunks",
    )
    parser.add_argument(
        "--narrow",
        nargs="*",
        default=["resnet18 layer2 half 55x100", "resnet18 layer3 full 110x200"],
    )
    parser.add_argument("--out", help="write the rows as JSON here")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    candidates = [c for c in CANDIDATES if not args.quick or c.arch == "resnet18"]
    if args.only:
        unknown = sorted(set(args.only) - {c.name for c in CANDIDATES})
        if unknown:
            parser.error(f"unknown --only {unknown}; candidates: {[c.name for c in CANDIDATES]}")
        candidates = [c for c in candidates if c.name in args.only]
    load = os.getloadavg()[0]
    start = time.perf_counter()
    rows = []
    for trunk in candidates:
        rows.append(
            measure(
                trunk,
                threads=args.threads,
                reps=args.reps,
                seconds=args.seconds,
                widths=args.widths if trunk.name in args.narrow else None,
                trpo_batch=args.trpo_batch,
            )
        )
        print(f"measured {trunk.name} ({time.perf_counter() - start:.0f} s)", flush=True)
    _, trainer = visual_networks(tuple(rows[-1].feature_shape))
    print()
    print(tables(rows, threads=args.threads, value_epochs=int(trainer.value_epochs)))
    print(
        f"\n{time.perf_counter() - start:.0f} s; load average {load:.2f} at the start, "
        f"{os.getloadavg()[0]:.2f} at the end; TRPO at batch {args.trpo_batch}; torch "
        f"{torch.__version__}, {os.cpu_count()} CPUs"
    )
    if args.out:
        with open(args.out, "w") as f:
            json.dump([asdict(r) for r in rows], f, indent=1)


if __name__ == "__main__":
    main()

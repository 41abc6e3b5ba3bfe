"""Benchmark: how close one SORL update runs to this CPU's matmul rate (is the update compute-bound here?).

Counts the floating-point operations of our default update (``SORLUpdater``, the plain-tensor path) with torch's
``FlopCounterMode`` over ``--updates`` updates (the same seed, so the same step counts k as the timed run), times
those updates, and times the yardstick: the same matrix products as plain ``torch.mm`` / ``torch.addmm`` calls in
a loop (the shapes the counter saw, in the proportions it saw them). The ratio "update GFLOP/s over matmul
GFLOP/s" is the fraction of the machine's attainable matmul rate the update reaches; 1 / ratio bounds what any
rewrite of the same arithmetic could gain on this CPU in fp32. Embedded-default sizes by default (obs 2, action
2, 3 x 128, batch 256), one thread (the side-by-side main-job timing's setting)::

    python benchmarks/update_roofline.py --threads 1
    python benchmarks/update_roofline.py --threads 1 --hidden 512 --layers 4 --obs-dim 28 --action-dim 5
    python benchmarks/update_roofline.py --threads 2 --hidden 512 --layers 4 --obs-dim 28 --action-dim 5 \
        --math reference --compile     # the authors' update (joint Adam, leaked TD gradient), compiled

``--math reference`` counts and times the reference math (``optimizer="reference"``, ``detach_next_action=False``);
``--compile`` times the compiled update (the operations are counted on an eager twin with the same weights).

SORL: Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from torchrl_sorl.trainer import SORLUpdater

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import add_common_arguments, apply_threads, exit_if_parse_only, machine, report  # noqa: E402
from update_rate import build, random_batch  # noqa: E402  (benchmarks/ is not a package)

MATMULS = {"aten.mm", "aten.addmm", "aten.bmm", "aten.baddbmm"}


class _Shapes(torch.utils._python_dispatch.TorchDispatchMode):
    """Records the (batch, m, k, n) of every matrix product (mm / addmm: batch 1; bmm / baddbmm) it sees."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: collections.Counter = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func.overloadpacket)
        if name in MATMULS:
            a, b = (args[-2], args[-1]) if name in ("aten.addmm", "aten.baddbmm") else (args[0], args[1])
            self.seen[(a.shape[0] if a.dim() == 3 else 0, *a.shape[-2:], b.shape[-1])] += 1
        return func(*args, **(kwargs or {}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(parser)
    parser.set_defaults(obs_dim=2, action_dim=2, hidden=128, layers=3, device="cpu")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--updates", type=int, default=60, help="updates counted and timed")
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds; the best counts (a quiet spell)")
    parser.add_argument("--math", choices=("default", "reference"), default="default",
                        help="default: separate Adams, detached next action; reference: the authors' update")
    parser.add_argument("--compile", action="store_true", help="time the compiled update")
    args = parser.parse_args()
    exit_if_parse_only(args)
    device = apply_threads(args)
    reference = args.math == "reference"

    def make(compile: bool) -> SORLUpdater:
        torch.manual_seed(0)
        loss = build(args.obs_dim, args.action_dim, device, args.hidden, not reference, args.layers)
        return SORLUpdater(loss, optimizer="reference" if reference else "separate", compile=compile)

    updater = make(args.compile)
    counted = make(False) if args.compile else updater  # FlopCounterMode counts the eager twin's operations
    batch = random_batch(args.batch, args.obs_dim, args.action_dim, device)
    for _ in range(40 if args.compile else 10):  # warm-up (allocator, first calls; every k compiled)
        updater.step(batch)

    torch.manual_seed(1)
    counter, shapes = FlopCounterMode(display=False), _Shapes()
    with counter, shapes:
        for _ in range(args.updates):
            counted.step(batch)
    flops = counter.get_total_flops() / args.updates
    matmul_flops = sum(v for op, v in counter.get_flop_counts()["Global"].items() if str(op) in MATMULS)
    matmul_flops /= args.updates

    def update_rate() -> float:
        torch.manual_seed(1)  # the counted updates' step counts k
        start = time.perf_counter()
        for _ in range(args.updates):
            updater.step(batch)
        return args.updates / (time.perf_counter() - start)

    operands = [((torch.randn(g, m, k), torch.randn(g, k, n)) if g else (torch.randn(m, k), torch.randn(k, n)), count)
                for (g, m, k, n), count in shapes.seen.items()]
    yard_flops = sum(2 * a.numel() * b.shape[-1] * count for (a, b), count in operands)

    def matmul_rate() -> float:  # GFLOP/s of the counted products (every call), back to back
        start = time.perf_counter()
        for (a, b), count in operands:
            for _ in range(count):
                torch.matmul(a, b)
        return yard_flops / (time.perf_counter() - start) / 1e9

    rates = [(update_rate(), matmul_rate()) for _ in range(args.rounds)]
    ups = max(r for r, _ in rates)
    peak = max(g for _, g in rates)
    achieved = ups * matmul_flops / 1e9
    lines = [
        f"## Update roofline: {datetime.date.today()}, {machine(device)}",
        "",
        f"{args.math} math{', compiled' if args.compile else ''}; "
        f"{args.hidden} x {args.layers} networks, obs {args.obs_dim}, action {args.action_dim}, batch {args.batch}; "
        f"{args.updates} updates counted (FlopCounterMode) and timed, best of {args.rounds} rounds.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| GFLOP per update (all counted ops) | {flops / 1e9:.3f} |",
        f"| of which matrix products | {matmul_flops / 1e9:.3f} ({matmul_flops / flops:.0%}) |",
        f"| distinct matmul shapes (mm, addmm, bmm, baddbmm) | {len(shapes.seen)}, "
        f"{yard_flops / args.updates / 1e9:.3f} GFLOP per update |",
        f"| updates per second | {ups:.1f} |",
        f"| update's matmul GFLOP/s | {achieved:.1f} |",
        f"| yardstick: the same products back to back, GFLOP/s | {peak:.1f} |",
        f"| update / yardstick | **{achieved / peak:.2f}** |",
        f"| time of the products alone per update (yardstick rate) | {matmul_flops / peak / 1e6:.1f} ms "
        f"of {1e3 / ups:.1f} ms |",
    ]
    report(lines, args.markdown)


if __name__ == "__main__":
    main()

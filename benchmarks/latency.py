"""Benchmark: action latency (ms per call, no grad) of the plain actors and of FastPolicy, eager and compiled.

Reference sizes (obs 28, action 5, actor and critic 4 x 512). Rows: ShortcutActor M=1, M=8 and BestOfNActor
M=8 with best-of-32; columns: batch 1 and batch 256 for each path (plain, FastPolicy eager, compiled, compiled
with bf16 weights). Paths are timed interleaved (the median of
``--rounds`` rounds counts); ratios to the plain path in the same run are the portable figures.

    python benchmarks/latency.py
    python benchmarks/latency.py --device cuda --mode reduce-overhead
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, make_sorl_critic
from torchrl_sorl.modules.fast import FastPolicy

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402  (not a package)
    add_common_arguments,
    apply_threads,
    exit_if_parse_only,
    machine,
    report,
    synchronize,
)

CASES = (("ShortcutActor M=1", 1, None), ("ShortcutActor M=8", 8, None), ("BestOfNActor M=8, N=32", 8, 32))


def policies(args, device: torch.device, num_steps: int, num_samples: int | None) -> dict:
    torch.manual_seed(0)
    sizes = (args.hidden,) * args.layers
    actor = ShortcutActor(ShortcutNet(args.obs_dim, args.action_dim, hidden_sizes=sizes), num_steps=num_steps,
                          check_observations=args.check_observations).to(device)
    plain = actor
    if num_samples is not None:
        critic = [c.to(device) for c in make_sorl_critic(args.obs_dim, args.action_dim, hidden_sizes=sizes)]
        plain = BestOfNActor(actor, critic, num_samples=num_samples)
    return {"plain": plain, "fast": FastPolicy(plain, compile=False),
            "compiled": FastPolicy(plain, compile=True, mode=args.mode),
            "compiled bf16": FastPolicy(plain, compile=True, mode=args.mode, precision="bf16")}


def latency_ms(policy, td: TensorDict, repeats: int, device: torch.device) -> float:
    synchronize(device)
    start = time.perf_counter()
    for _ in range(repeats):
        policy(td)
    synchronize(device)
    return (time.perf_counter() - start) / repeats * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(parser)
    parser.add_argument("--repeats", type=int, default=50, help="calls per timed round (batch 256: a fifth)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--mode", default=None, help="torch.compile mode of the compiled path",
                        choices=("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"))
    parser.add_argument("--check-observations", action="store_true", help="keep the actors' NaN check (a sync)")
    args = parser.parse_args()
    device = apply_threads(args)
    exit_if_parse_only(args, [(FastPolicy, {"compile": True, "mode": args.mode, "precision": "bf16"})])
    paths = ("plain", "fast", "compiled", "compiled bf16")
    header = " | ".join(f"{p} b{b}" for b in (1, 256) for p in paths)
    lines = [
        f"### {datetime.date.today()} on {machine(device)} (torch {torch.__version__})",
        "",
        f"Action latency, ms per call, no grad, MLPs {args.layers} x {args.hidden}, observation checks "
        f"{'on' if args.check_observations else 'off'}; `fast` = FastPolicy(compile=False), `compiled` = "
        f"FastPolicy(compile=True), `compiled bf16` with precision='bf16'; ratio = plain / the faster compiled "
        f"path. Median of {args.rounds} interleaved rounds.",
        "",
        f"| policy | {header} | ratio b1 | ratio b256 |",
        "|" + "---|" * (3 + 2 * len(paths)),
    ]
    for label, num_steps, num_samples in CASES:
        paths_here = policies(args, device, num_steps, num_samples)
        times: dict[tuple[str, int], list[float]] = {}
        with torch.no_grad():
            tds = {b: TensorDict(observation=torch.randn(b, args.obs_dim, device=device), batch_size=[b])
                   for b in (1, 256)}
            for policy in paths_here.values():  # warm-up (compiles one graph per batch shape)
                for td in tds.values():
                    for _ in range(3):
                        policy(td)
            for _ in range(args.rounds):
                for b, td in tds.items():
                    repeats = args.repeats if b == 1 else max(1, args.repeats // 5)
                    for name, policy in paths_here.items():
                        times.setdefault((name, b), []).append(latency_ms(policy, td, repeats, device))
        median = {key: statistics.median(v) for key, v in times.items()}
        cells = " | ".join(f"{median[(p, b)]:.3f}" for b in (1, 256) for p in paths)
        best = {b: min(median[("compiled", b)], median[("compiled bf16", b)]) for b in (1, 256)}
        ratios = " | ".join(f"{median[('plain', b)] / best[b]:.2f}" for b in (1, 256))
        lines.append(f"| {label} | {cells} | {ratios} |")
        print(lines[-1], flush=True)
    report(lines, args.markdown)


if __name__ == "__main__":
    main()

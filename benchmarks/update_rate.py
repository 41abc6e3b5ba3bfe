"""Benchmark: SORL updates per second, our update paths beside a plain-PyTorch yardstick timed in the same run.

Reference sizes by default (obs 28, action 5 as cube-single; actor and critic 4 x 512, ensemble of 2, batch
256). Every configuration is built and warmed up first, then timed in interleaved rounds (the median round
counts), so that a slow spell of a shared machine hits all of them alike. Ratios to the yardstick (a minimal
plain eager port of the detached math, ``benchmarks/yardstick.py``) are the figures that carry across machines;
the authors' JAX SORL ran at 0.62x that yardstick on the 2026-12-15 CPU (``issues show 8``). With
``--authors-python`` (a Python with JAX and the authors' dependencies) and ``--reference`` (their checkout), their
jitted update is timed in the same rounds (``scripts/authors_update_rate.py``, a child process that runs a round
when asked), and `x JAX` is measured, not estimated.

    python benchmarks/update_rate.py                                    # reference sizes, CPU
    python benchmarks/update_rate.py --authors-python /work/jaxvenv/bin/python --reference /work/sorl_ref
    python benchmarks/update_rate.py --hidden 128 --layers 3 --obs-dim 2 --action-dim 2  # embedded default
    python benchmarks/update_rate.py --device cuda --cudagraph          # GPU, with the CUDA-graph rows

The "unguarded" rows are ``SORLUpdater(check_finite=False)`` (no state copy, no finite check); the line under
the table gives each guarded path's rate over its unguarded one (the guard's cost).
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.trainer import SORLUpdater

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    add_common_arguments,
    apply_threads,
    exit_if_parse_only,
    machine,
    report,
    synchronize,
)
from yardstick import YardstickUpdate, random_tensors  # noqa: E402  (benchmarks/ is not a package)

JAX_PER_YARDSTICK = 0.62  # authors' JAX SORL / yardstick, measured once on one CPU (issue 8); an estimate elsewhere


def random_batch(n: int, obs_dim: int, action_dim: int, device: torch.device) -> TensorDict:
    obs, action, next_obs, reward, _ = random_tensors(n, obs_dim, action_dim, device)
    return TensorDict(
        {
            "observation": obs, "action": action, ("next", "observation"): next_obs,
            ("next", "reward"): reward.unsqueeze(-1), ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        batch_size=[n],
        device=device,
    )


def build(obs_dim: int, action_dim: int, device: torch.device, hidden: int, detach: bool = True,
          layers: int = 4) -> SORLLoss:
    sizes = (hidden,) * layers
    actor = ShortcutActor(ShortcutNet(obs_dim, action_dim, hidden_sizes=sizes))
    critic = make_sorl_critic(obs_dim, action_dim, hidden_sizes=sizes)
    loss = SORLLoss(actor, critic, detach_next_action=detach).to(device)
    loss.make_value_estimator(gamma=0.99)
    return loss


def configurations(args) -> list[tuple[str, dict]]:
    """(row label, SORLUpdater options) of our paths; ``optimizer``/``detach`` pick the math."""
    rows = []
    for optimizer, detach, math in (("separate", True, "default (separate, detached)"),
                                    ("reference", False, "reference math (reference, leaked TD gradient)"),
                                    ("reference", True, "reference optimizer, detached")):
        base = {"optimizer": optimizer, "detach": detach}
        # "plain": through the TorchRL modules (fused=False); "fused": on plain tensors (the default, fused="auto")
        variants = [("plain", {"fused": False}), ("fused", {"fused": True}),
                    ("plain unguarded", {"fused": False, "check_finite": False}),
                    ("fused unguarded", {"fused": True, "check_finite": False})]
        if not args.skip_bf16:
            variants.append(("fused bf16", {"fused": True, "precision": "bf16"}))
        if not args.skip_compile:
            variants += [("plain compile", {"fused": False, "compile": True}),
                         ("fused compile", {"fused": True, "compile": True})]
            variants += [] if args.skip_bf16 else [("fused bf16 compile", {"fused": True, "compile": True,
                                                                            "precision": "bf16"})]
        if args.cudagraph:
            variants += [("fused cudagraph", {"fused": True, "cudagraph": True}),
                         ("fused cudagraph unguarded", {"fused": True, "cudagraph": True, "check_finite": False})]
            variants += [] if args.skip_bf16 else [("fused bf16 cudagraph", {"fused": True, "cudagraph": True,
                                                                              "precision": "bf16"})]
        rows += [(f"{math}: {name}", {**base, **options}) for name, options in variants]
    return rows


def make_runner(args, device: torch.device, options: dict) -> Callable[[], None]:
    torch.manual_seed(0)
    options = dict(options)
    loss = build(args.obs_dim, args.action_dim, device, args.hidden, options.pop("detach"), args.layers)
    updater = SORLUpdater(loss, **options)
    batch = random_batch(args.batch, args.obs_dim, args.action_dim, device)
    return lambda: updater.step(batch)


def make_yardstick(args, device: torch.device, bf16: bool) -> Callable[[], None]:
    torch.manual_seed(0)
    update = YardstickUpdate(args.obs_dim, args.action_dim, args.hidden, args.layers, bf16=bf16, device=device)
    batch = random_tensors(args.batch, args.obs_dim, args.action_dim, device)
    return lambda: update.step(*batch)


class AuthorsUpdate:
    """The authors' jitted update in a child process (``scripts/authors_update_rate.py``), timed one round at a
    time when asked, so its rounds interleave with ours."""

    SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "authors_update_rate.py"

    def __init__(self, args) -> None:
        command = [args.authors_python, str(self.SCRIPT), "--reference", str(args.reference), "--obs-dim",
                   str(args.obs_dim), "--action-dim", str(args.action_dim), "--hidden", str(args.hidden),
                   "--layers", str(args.layers), "--batch", str(args.batch), "--warmup", str(args.warmup)]
        self.child = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        started = self._read()
        self.version, self.warmup_s = started["jax"], started["warmup_s"]

    def _read(self) -> dict:
        line = self.child.stdout.readline()
        if not line:
            raise RuntimeError(f"the authors' update process stopped (exit {self.child.wait()}); see its stderr")
        return json.loads(line)

    def timed(self, n: int) -> float:
        self.child.stdin.write(f"{n}\n")
        self.child.stdin.flush()
        return self._read()["updates_per_s"]

    def close(self) -> None:
        self.child.stdin.close()
        self.child.wait()


def timed(run: Callable[[], None], n: int, device: torch.device, seed: int) -> float:
    torch.manual_seed(seed)  # the same step counts k for every configuration in a round
    synchronize(device)
    start = time.perf_counter()
    for _ in range(n):
        run()
    synchronize(device)
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(parser)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--updates", type=int, default=10, help="updates per timed round")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the median counts")
    parser.add_argument("--warmup", type=int, default=40, help="updates before timing (every k pair, compiled)")
    parser.add_argument("--skip-compile", action="store_true")
    parser.add_argument("--skip-bf16", action="store_true", help="drop the bf16 rows (slow without bf16 units)")
    parser.add_argument("--cudagraph", action="store_true", help="add the CUDA-graph rows (needs --device cuda)")
    parser.add_argument("--only", nargs="+", default=None,
                        help="run only the rows whose label contains one of these texts")
    parser.add_argument("--authors-python", default=None,
                        help="a Python with JAX and the authors' dependencies: adds their jitted update as a row")
    parser.add_argument("--reference", type=Path, default=None, help="checkout of nico-espinosadice/SORL")
    args = parser.parse_args()
    if (args.authors_python is None) != (args.reference is None):
        parser.error("--authors-python and --reference go together")
    device = apply_threads(args)
    if args.cudagraph and device.type != "cuda":
        parser.error("--cudagraph needs --device cuda")
    exit_if_parse_only(args, [(SORLUpdater, {k: v for k, v in options.items() if k != "detach"})
                              for _, options in configurations(args)])

    runners = {"yardstick (plain PyTorch eager, fp32)": make_yardstick(args, device, False)}
    if not args.skip_bf16:
        runners["yardstick under bf16 autocast"] = make_yardstick(args, device, True)
    for label, options in configurations(args):
        if args.only is None or any(text in label for text in args.only):
            runners[label] = make_runner(args, device, options)
    warmup_s: dict[str, float] = {}
    for label, run in runners.items():
        start = time.perf_counter()
        for _ in range(args.warmup):
            run()
        warmup_s[label] = time.perf_counter() - start
        print(f"warm: {label} ({warmup_s[label]:.0f} s)", flush=True)
    authors = AuthorsUpdate(args) if args.authors_python else None
    jax_label = f"the authors' jitted update (JAX {authors.version}, fp32)" if authors else None
    if authors:
        warmup_s[jax_label] = authors.warmup_s
    rates: dict[str, list[float]] = {label: [] for label in [*runners, *([jax_label] if authors else [])]}
    for round_ in range(args.rounds):
        for label, run in runners.items():
            rates[label].append(timed(run, args.updates, device, seed=round_))
        if authors:
            rates[jax_label].append(authors.timed(args.updates))
    if authors:
        authors.close()
    median = {label: statistics.median(r) for label, r in rates.items()}
    yardstick = median["yardstick (plain PyTorch eager, fp32)"]
    jax_per_yardstick = median[jax_label] / yardstick if authors else JAX_PER_YARDSTICK  # measured, or the estimate
    versus = ("`x JAX` = updates/s over the authors' row, timed in the same rounds; `per round` = the median and "
              "range of each round's own ratio to the authors' rate in that round (paired, so a slow spell of the "
              "machine that hits both cancels)" if authors else
              f"`x JAX` = ratio / {JAX_PER_YARDSTICK}, an estimate from one CPU measurement of the authors' code")

    lines = [
        f"### {datetime.date.today()} on {machine(device)} (torch {torch.__version__})",
        "",
        f"Full SORL update (critic + actor Adam steps + both target updates), batch {args.batch}, obs "
        f"{args.obs_dim}, action {args.action_dim}, MLPs {args.layers} x {args.hidden}; median of {args.rounds} "
        f"interleaved rounds of {args.updates} updates (min-max in brackets). {versus}. `warm-up s`: the "
        f"{args.warmup} warm-up updates, compiling included (less when torch's compile cache already holds the graphs).",
        "",
        f"| update | updates/s | ratio to yardstick | x JAX{' | x JAX per round' if authors else ' (est.)'} | warm-up s |",
        f"|---|---|---|---|{'---|' if authors else ''}---|",
    ]
    for label, rate in median.items():
        spread = f"{min(rates[label]):.2f}-{max(rates[label]):.2f}"
        ratio = rate / yardstick
        paired = ""
        if authors:
            per_round = [ours / theirs for ours, theirs in zip(rates[label], rates[jax_label], strict=True)]
            paired = f" {statistics.median(per_round):.2f} ({min(per_round):.2f}-{max(per_round):.2f}) |"
        lines.append(f"| {label} | {rate:.2f} ({spread}) | {ratio:.2f} | {ratio / jax_per_yardstick:.2f} |{paired} "
                     f"{warmup_s[label]:.0f} |")
    guard = [f"{label}: {median[label] / median[label + ' unguarded']:.3f}" for label in median
             if label + " unguarded" in median]
    if guard:
        lines += ["", "Guarded / unguarded updates per second (the finite-update guard's cost, check_finite=True vs "
                  "False, same rounds): " + "; ".join(guard) + "."]
    report(lines, args.markdown)


if __name__ == "__main__":
    main()

"""Benchmark: SORL updates per second (eager vs torch.compile) and action latency of the actors.

Reference sizes (actor and critic 4 x 512, ensemble of 2, batch 256). Run on demand:

    python benchmarks/update_rate.py --device cpu --updates 30 --markdown benchmarks/RESULTS.md

Ratios between modes measured in the same run are the meaningful figures on a shared CPU; absolute times are
only meaningful on a dedicated GPU.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import time

import torch
from tensordict import TensorDict

from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.trainer import SORLUpdater


def random_batch(n: int, obs_dim: int, action_dim: int, device: torch.device) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(n, obs_dim), "action": torch.rand(n, action_dim) * 2 - 1,
            ("next", "observation"): torch.randn(n, obs_dim), ("next", "reward"): -torch.rand(n, 1),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        batch_size=[n],
    ).to(device)


def build(obs_dim: int, action_dim: int, device: torch.device, hidden: int) -> SORLLoss:
    sizes = (hidden,) * 4
    actor = ShortcutActor(ShortcutNet(obs_dim, action_dim, hidden_sizes=sizes))
    loss = SORLLoss(actor, make_sorl_critic(obs_dim, action_dim, hidden_sizes=sizes)).to(device)
    loss.make_value_estimator(gamma=0.99)
    return loss


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def updates_per_second(args, device: torch.device, compile: bool) -> float:
    torch.manual_seed(0)
    updater = SORLUpdater(build(args.obs_dim, args.action_dim, device, args.hidden), compile=compile)
    batch = random_batch(args.batch, args.obs_dim, args.action_dim, device)
    # warm-up covers every k of the critic and actor draws (compiled graphs are built per k)
    for k in updater.loss.k_values:
        updater._critic_backward(batch, k)
        updater._actor_backward(batch, k)
    for _ in range(args.warmup):
        updater.step(batch)
    synchronize(device)
    start = time.perf_counter()
    for _ in range(args.updates):
        updater.step(batch)
    synchronize(device)
    return args.updates / (time.perf_counter() - start)


def latency_ms(policy, observation: torch.Tensor, repeats: int, device: torch.device) -> float:
    td = TensorDict(observation=observation, batch_size=observation.shape[:-1])
    with torch.no_grad():
        for _ in range(3):
            policy(td.clone())
        synchronize(device)
        start = time.perf_counter()
        for _ in range(repeats):
            policy(td.clone())
        synchronize(device)
    return (time.perf_counter() - start) / repeats * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--obs-dim", type=int, default=28)  # cube-single
    parser.add_argument("--action-dim", type=int, default=5)
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--latency-repeats", type=int, default=50)
    parser.add_argument("--skip-compile", action="store_true")
    parser.add_argument("--markdown", default=None, help="append the result table to this file")
    args = parser.parse_args()
    device = torch.device(args.device)
    machine = torch.cuda.get_device_name(device) if device.type == "cuda" else f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} threads"

    lines = [
        f"### {datetime.date.today()} on {machine} (torch {torch.__version__})",
        "",
        f"Full SORL update (critic + actor Adam steps + both target updates), batch {args.batch}, "
        f"obs {args.obs_dim}, action {args.action_dim}, MLPs 4 x {args.hidden}:",
        "",
        "| mode | updates/s | ratio to eager |",
        "|---|---|---|",
    ]
    eager = updates_per_second(args, device, compile=False)
    lines.append(f"| eager | {eager:.2f} | 1.00 |")
    if not args.skip_compile:
        compiled = updates_per_second(args, device, compile=True)
        lines.append(f"| torch.compile | {compiled:.2f} | {compiled / eager:.2f} |")

    torch.manual_seed(0)
    loss = build(args.obs_dim, args.action_dim, device, args.hidden)
    actor = loss.actor_network
    lines += ["", "Action latency (ms per call, no grad):", "", "| policy | batch 1 | batch 256 |", "|---|---|---|"]
    observations = {b: torch.randn(b, args.obs_dim, device=device) for b in (1, 256)}
    for steps in (1, 2, 4, 8):
        actor.num_steps = steps
        cells = [f"{latency_ms(actor, observations[b], args.latency_repeats, device):.3f}" for b in (1, 256)]
        lines.append(f"| ShortcutActor M={steps} | {' | '.join(cells)} |")
    actor.num_steps = 4
    for n in (1, 8, 32):
        best = BestOfNActor.from_loss(loss, num_samples=n)
        cells = [f"{latency_ms(best, observations[b], args.latency_repeats, device):.3f}" for b in (1, 256)]
        lines.append(f"| BestOfNActor N={n}, M=4 | {' | '.join(cells)} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.markdown:
        with open(args.markdown, "a") as f:
            f.write("\n" + text)


if __name__ == "__main__":
    main()

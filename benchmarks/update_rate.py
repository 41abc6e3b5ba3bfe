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


# (optimizer mode, detach_next_action): the trainer's two studied settings and the reference optimiser detached
MODES = (("reference", False), ("separate", True), ("reference", True))


def build(obs_dim: int, action_dim: int, device: torch.device, hidden: int, detach: bool = True) -> SORLLoss:
    sizes = (hidden,) * 4
    actor = ShortcutActor(ShortcutNet(obs_dim, action_dim, hidden_sizes=sizes))
    critic = make_sorl_critic(obs_dim, action_dim, hidden_sizes=sizes)
    loss = SORLLoss(actor, critic, detach_next_action=detach).to(device)
    loss.make_value_estimator(gamma=0.99)
    return loss


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def updates_per_second(args, device: torch.device, optimizer: str, detach: bool, compile: bool) -> float:
    torch.manual_seed(0)
    loss = build(args.obs_dim, args.action_dim, device, args.hidden, detach)
    updater = SORLUpdater(loss, optimizer=optimizer, compile=compile)
    batch = random_batch(args.batch, args.obs_dim, args.action_dim, device)
    # warm-up: enough updates that every k of both draws has been seen (compiled graphs are built per k)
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
    parser.add_argument("--warmup", type=int, default=40)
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
        "| optimizer | detach_next_action | compile | updates/s | ratio to the first row |",
        "|---|---|---|---|---|",
    ]
    first = None
    for optimizer, detach in MODES:
        for compile in (False,) if args.skip_compile else (False, True):
            rate = updates_per_second(args, device, optimizer, detach, compile)
            first = first or rate
            lines.append(f"| {optimizer} | {detach} | {compile} | {rate:.2f} | {rate / first:.2f} |")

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

"""Why best-of-N collapses on a checkpoint: where its episodes end, and how its candidates' Q differ.

For one checkpoint (a run's ``checkpoints`` folder) at M steps, for N = 1 and each best-of-N rule given: the
episodes still running after ``--steps`` steps, how far they moved over the last 100, and where they are; then, at
the states of the N = 1 episodes, the spread of the N candidates' mean Q (max - median) against the two members'
disagreement and |Q|, and the norm of the candidate argmax keeps against all candidates'. Writes a markdown table
(docs/results/verifier/why.md)::

    python scripts/verifier_trap.py --checkpoint runs/collapse/reference/seed0/checkpoints --num-steps 4 \\
        --rules argmax margin:0.02 consensus:0.05 --out docs/results/verifier/why.md

SORL: Espinosa-Dice et al., arXiv 2505.22866; the rules: ``torchrl_sorl.modules.verifier``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_sorl.acting import make_policy
from torchrl_sorl.checkpoint import read_checkpoint, resolve_checkpoint
from torchrl_sorl.envs import make_ogbench_env
from torchrl_sorl.modules import BestOfNActor
from torchrl_sorl.trainer.evaluate import load_trained_loss, task_of


def rollout(loss, task: str, num_steps: int, num_samples: int, rule: str, envs: int, steps: int) -> dict:
    """``steps`` steps of ``envs`` episodes (evaluation seed 0); the observations and which episodes ended."""
    env = make_ogbench_env(task, num_envs=envs, seed=0)
    torch.manual_seed(0)
    policy = make_policy(loss, num_steps, num_samples, rule)
    td, ended, positions = env.reset(), torch.zeros(envs, dtype=torch.bool), []
    with torch.no_grad():
        for _ in range(steps):
            td = policy(td)
            positions.append(td["observation"].clone())  # a maze's first two entries are its (x, y)
            td, root = env.step_and_maybe_reset(td)
            ended |= td["next", "done"].reshape(envs)
            td = root
    env.close()
    return {"observations": torch.stack(positions), "ended": ended}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--num-steps", type=int, default=4)
    parser.add_argument("--num-samples", type=int, default=4, help="N of the best-of-N rows")
    parser.add_argument("--rules", nargs="+", default=["argmax"])
    parser.add_argument("--envs", type=int, default=10)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    path = resolve_checkpoint(args.checkpoint)
    state = read_checkpoint(path, ["config", "loss_module"])
    task = task_of(state["config"])
    loss = load_trained_loss(path, state, make_ogbench_env(task))
    m = args.num_steps
    lines = [f"`python scripts/verifier_trap.py --checkpoint {args.checkpoint} --num-steps {m} --num-samples "
             f"{args.num_samples} --rules {' '.join(args.rules)}`: {args.envs} episodes (evaluation seed 0), "
             f"{args.steps} steps, M = {m}.", "",
             "| policy | episodes ended | still running: distance moved in the last 100 steps | still running: where (x, y), first 4 |",
             "|---|---|---|---|"]
    base = None
    for n, rule in [(1, "argmax"), *((args.num_samples, r) for r in args.rules)]:
        out = rollout(loss, task, m, n, rule, args.envs, args.steps)
        base = out if base is None else base
        running = ~out["ended"]
        xy = out["observations"][..., :2]
        moved = (xy[-1] - xy[-100]).norm(dim=-1)[running]
        where = ", ".join(f"({x:.1f}, {y:.1f})" for x, y in xy[-1][running][:4].tolist())
        label = "N = 1" if n == 1 else f"N = {n}, `{rule}`"
        lines.append(f"| {label} | {int(out['ended'].sum())} of {args.envs} | "
                     f"{moved.mean():.2f} | {where or '-'} |" if running.any() else
                     f"| {label} | {args.envs} of {args.envs} | - | - |")
    states = base["observations"][::10].reshape(-1, base["observations"].shape[-1])
    actor, best_of_n = loss.actor_network, BestOfNActor.from_loss(loss, num_samples=16, num_steps=m)
    actor.num_steps = m
    with torch.no_grad():
        observations = TensorDict({"observation": states.repeat(16, 1)}, batch_size=[16 * states.shape[0]])
        candidates = actor(observations)["action"].reshape(16, states.shape[0], -1)
        members = best_of_n.member_values(TensorDict({"observation": states}, batch_size=[states.shape[0]]),
                                          candidates, m)
    q = members.mean(0)
    kept = q.argmax(0)
    norms = candidates.norm(dim=-1)
    rows = torch.arange(states.shape[0])
    lines += ["", f"At {states.shape[0]} states of the N = 1 episodes, 16 candidates each (M = {m}):", "",
              "| candidates' mean Q, max - median | the two members' disagreement | \\|Q\\| (median) | "
              "argmax's action norm | all candidates' action norm |", "|---|---|---|---|---|",
              f"| {(q.max(0).values - q.median(0).values).mean():.2f} | {(members[0] - members[1]).abs().mean():.2f} | "
              f"{q.abs().median():.1f} | {norms[kept, rows].mean():.2f} | {norms.mean():.2f} |"]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        args.out.write_text(text)


if __name__ == "__main__":
    main()

"""Tutorial 3: an OGBench dataset made with the benchmark's oracles, the Hydra trainer, the M x N scaling report.

1. Generate a small pointmaze-medium "navigate" dataset locally (OGBench's oracle-subgoal procedure, no download).
2. Train SORL on it with the Hydra trainer, `examples/sorl/train.py`, through command-line overrides.
3. Read what the run wrote: the steps M x best-of-N table (`scaling.csv`, `scaling.md`) and its two plots.

    python examples/tutorials/train_and_scale.py                 # the run shown on the site (~10 min, 2 cores)
    python examples/tutorials/train_and_scale.py --episodes 2 --episode-steps 60 --updates 50 --hidden 16 \
        --batch-size 32 --eval-episodes 1 --sweep-steps 1 --sweep-samples 1,2             # seconds
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from torchrl_sorl.data import generate_ogbench_dataset, load_ogbench

ROOT = Path(__file__).resolve().parents[2]
DATASET = "pointmaze-medium-navigate-v0"  # what the generator makes: goal-agnostic navigation episodes
TASK = "pointmaze-medium-navigate-singletask-task3-v0"  # the same data, relabelled for task 3's goal


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "outputs/tutorials/train_and_scale")
    parser.add_argument("--episodes", type=int, default=100, help="generated training episodes")
    parser.add_argument("--episode-steps", type=int, default=1001, help="steps per generated episode")
    parser.add_argument("--updates", type=int, default=5000, help="optim.gradient_steps")
    parser.add_argument("--hidden", type=int, default=128, help="width of the 3-layer actor and critic MLPs")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--eval-episodes", type=int, default=8, help="episodes per (M, N) cell")
    parser.add_argument("--sweep-steps", default="1,2,4,8", help="Euler steps M to sweep")
    parser.add_argument("--sweep-samples", default="1,4", help="best-of-N values to sweep")
    args = parser.parse_args(argv)

    # 1. The dataset: <data>/pointmaze-medium-navigate-v0.npz (+ -val.npz), the layout of OGBench's own files.
    data_dir, run_dir = args.out / "data", args.out / "run"
    start = time.perf_counter()
    train_file, _ = generate_ogbench_dataset(
        DATASET, data_dir / f"{DATASET}.npz", num_episodes=args.episodes,
        max_episode_steps=args.episode_steps, seed=0, progress=False,
    )  # fmt: skip
    buffer = load_ogbench(TASK, dataset_path=train_file, batch_size=args.batch_size)
    data = buffer[:]
    print(f"generated {train_file.name} in {time.perf_counter() - start:.0f} s: {len(buffer)} transitions, "
          f"observation {tuple(data['observation'].shape[1:])}, action {tuple(data['action'].shape[1:])}, "
          f"{int(data['next', 'terminated'].sum())} transitions reach task 3's goal")

    # 2. The Hydra trainer, as on the command line. task=default is the embedded pointmaze task 3 config; the
    #    overrides point it at our file and shrink the run. hydra.run.dir is where everything is written.
    overrides = [
        f"hydra.run.dir={run_dir}",
        f"task.dataset_dir={data_dir}", "task.generate.enabled=false",
        f"network.actor_hidden=[{args.hidden},{args.hidden},{args.hidden}]",
        f"network.critic_hidden=[{args.hidden},{args.hidden},{args.hidden}]",
        f"optim.gradient_steps={args.updates}", f"optim.batch_size={args.batch_size}",
        "eval.interval=0", "eval.final=false",  # the sweep below evaluates every M and N
        f"eval.num_envs={min(args.eval_episodes, 4)}",
        f"eval.sweep.num_steps=[{args.sweep_steps}]", f"eval.sweep.num_samples=[{args.sweep_samples}]",
        f"eval.sweep.num_episodes={args.eval_episodes}",
        f"checkpoint.interval={args.updates}", "logger.progress=false", f"logger.log_interval={max(args.updates // 5, 1)}",
    ]
    shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run: no checkpoint of an earlier one is resumed or listed
    command = [sys.executable, "examples/sorl/train.py", *overrides]
    shown = " \\\n    ".join(overrides).replace(f"{ROOT}{os.sep}", "")  # paths inside the repository: relative
    print(f"$ python examples/sorl/train.py \\\n    {shown}")
    start = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    run = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, check=False)
    if run.returncode != 0:
        raise RuntimeError(f"train.py failed ({run.returncode}):\n{run.stderr[-3000:]}")
    print(f"trained and swept in {time.perf_counter() - start:.0f} s; the run wrote:")
    skipped = {".hydra", "logs", "checkpoints"}
    for path in sorted(p for p in run_dir.rglob("*") if p.is_file() and not skipped & set(p.parts)):
        print(f"    {path.relative_to(run_dir)}")
    for path in sorted((run_dir / "checkpoints").glob("checkpoint-*")):  # TorchRL's format: one directory each
        print(f"    {path.relative_to(run_dir)}/ (manifest.json + {len(list(path.glob('components/*')))} components)")
    print(f"    logs/ ({sum(1 for _ in (run_dir / 'logs').rglob('*.csv'))} CSV scalars: critic/*, actor/*, time/*)")

    # 3. The report. scaling.md is the table the trainer prints; scaling.csv has one row per (M, N) cell.
    report = run_dir / "scaling"
    print((report / "scaling.md").read_text().split("\n\nAll results.")[0])
    with (report / "scaling.csv").open() as file:
        rows = list(csv.DictReader(file))
    best = max(rows, key=lambda r: (float(r["success_rate"]), -float(r["latency_ms_per_state"])))
    print(f"best cell: M={best['num_steps']} N={best['num_samples']}, success {float(best['success_rate']):.2f}, "
          f"{float(best['latency_ms_per_state']):.3f} ms per state; cheapest cell: "
          f"{min(float(r['latency_ms_per_state']) for r in rows):.3f} ms per state")
    for plot in ("scaling_success_vs_steps.png", "scaling_success_vs_latency.png"):
        print(f"plot: {(report / plot).relative_to(args.out)} ({(report / plot).stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main()

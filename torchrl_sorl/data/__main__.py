"""Command line: ``python -m torchrl_sorl.data {generate,convert} ...`` (see ``docs/data.md``).

A file's statistics, and two files' side by side, are the studies' ``examples/sorl/compare_dataset.py``.

>>> main(["generate", "pointmaze-medium-navigate-v0", "/tmp/pm.npz", "--num-episodes", "2"])  # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from torchrl_sorl.data.generation import generate_ogbench_dataset
from torchrl_sorl.data.ogbench import OGBenchName, load_ogbench


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m torchrl_sorl.data", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True)

    gen = sub.add_parser(
        "generate", help="generate an OGBench dataset (+ -val.npz) with its oracles"
    )
    gen.add_argument("dataset", help="e.g. cube-single-play-v0, pointmaze-medium-navigate-v0")
    gen.add_argument("out", help="output .npz path (the validation split goes to <out>-val.npz)")
    gen.add_argument("--num-episodes", type=int, help="train episodes (OGBench default: 1000)")
    gen.add_argument("--num-val-episodes", type=int, help="default: max(1, num_episodes // 10)")
    gen.add_argument("--max-episode-steps", type=int, help="default: 1001 (pointmaze giant: 2001)")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes")
    gen.add_argument(
        "--noise", type=float, help="action noise (OGBench: 0.1 manipulation, 0.5 pointmaze)"
    )
    gen.add_argument("--noise-smoothing", type=float, help="plan-oracle noise smoothing (0.5)")
    gen.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    conv = sub.add_parser("convert", help="convert an OGBench file into the memmap cache")
    conv.add_argument("name", help="e.g. cube-single-play-singletask-task2-v0")
    conv.add_argument(
        "--dataset-path", help="the train .npz (default: ~/.ogbench/data/<dataset>.npz)"
    )
    conv.add_argument("--cache-dir")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (2 with a one-line message for a user error).

    Bad names, arguments and files (``ValueError``, ``OSError``) print ``error: ...`` to stderr instead of a
    traceback; ``--verbose`` shows the traceback too.
    """
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    try:
        return _run(args)
    except (ValueError, OSError) as err:
        if args.verbose:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if args.command == "generate":
        paths = generate_ogbench_dataset(
            args.dataset,
            args.out,
            num_episodes=args.num_episodes,
            num_val_episodes=args.num_val_episodes,
            max_episode_steps=args.max_episode_steps,
            seed=args.seed,
            num_workers=args.workers,
            noise=args.noise,
            noise_smoothing=args.noise_smoothing,
            progress=not args.no_progress,
        )
        print(*paths, sep="\n")
    else:
        OGBenchName.parse(args.name)
        for split in ("train", "val"):
            rb = load_ogbench(
                args.name, dataset_path=args.dataset_path, split=split, cache_dir=args.cache_dir
            )
            print(f"{split}: {len(rb)} transitions")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Statistics of OGBench files, to compare a generated dataset with OGBench's own (see ``docs/data.md``).

    python examples/sorl/compare_dataset.py info data/cube-single-play-v0.npz --task cube-single-singletask-task2-v0
    python examples/sorl/compare_dataset.py compare ref/cube-single-play-v0.npz data/cube-single-play-v0.npz \
        --task cube-single-singletask-task2-v0

``info`` prints one file's statistics as JSON (``sorl_lab.dataset_stats.npz_statistics``), ``compare`` both
files' as a markdown table. Bad names, arguments and files print ``error: ...`` on stderr and exit with status 2
(``--verbose``: the traceback too). Generating and caching a dataset is the library's ``python -m torchrl_sorl.data``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from sorl_lab.dataset_stats import comparison_table, npz_statistics

TASK_HELP = ("single-task env or task name for success rates, e.g. cube-single-singletask-task2-v0 or "
             "cube-single-play-singletask-task2-v0 (the file's widths must be the env's)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python examples/sorl/compare_dataset.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level, tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="statistics of an OGBench .npz file")
    info.add_argument("path")
    info.add_argument("--task", help=TASK_HELP)
    comp = sub.add_parser("compare", help="markdown table of two OGBench files' statistics")
    comp.add_argument("reference")
    comp.add_argument("candidate")
    comp.add_argument("--task", help=TASK_HELP)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (2 with a one-line message for a user error)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    try:
        if args.command == "info":
            print(json.dumps(npz_statistics(args.path, args.task), indent=2))
        else:
            stats = [npz_statistics(p, args.task) for p in (args.reference, args.candidate)]
            print(comparison_table(*stats, names=("reference", "candidate")))
    except (ValueError, OSError) as err:
        if args.verbose:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

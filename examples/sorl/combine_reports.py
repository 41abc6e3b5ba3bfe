"""Combine several runs' scaling sweeps into one report, e.g. the sequential-extrapolation experiment.

Train with different back-propagated step counts, then plot success vs inference steps for each
(max_k_backprop, best-of-N) pair (SORL, arXiv 2505.22866, "sequential extrapolation"):

    python examples/sorl/train.py -m loss.max_k_backprop=1,2,8 'hydra.sweep.subdir=k${loss.max_k_backprop}/seed${seed}'
    python examples/sorl/combine_reports.py multirun/<task>/*/*/scaling/scaling.csv --out extrapolation

(one folder per job: the default subdir, ``seed${seed}``, would give all three the same folder, which a run refuses).

Seeds of the same configuration are averaged.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from torchrl_sorl.scaling import write_scaling_report


def read_rows(paths: list[Path]) -> list[dict]:
    """Rows of every ``scaling.csv``, numbers parsed back from text."""
    rows = []
    for path in paths:
        with path.open(newline="") as file:
            for row in csv.DictReader(file):
                rows.append({k: _number(v) for k, v in row.items()})
    if not rows:
        raise ValueError(f"no sweep rows in {[str(p) for p in paths]}")
    return rows


def _number(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            continue
    return text


def main(argv: list[str] | None = None) -> dict[str, Path]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", nargs="+", type=Path, help="scaling.csv files written by train.py / evaluate.py")
    parser.add_argument("--out", type=Path, default=Path("extrapolation"))
    parser.add_argument("--series", nargs="+", default=["max_k_backprop", "num_samples"])
    args = parser.parse_args(argv)
    try:
        rows = read_rows(args.csv)
    except (OSError, ValueError) as err:  # a wrong path or an empty file: say so, no traceback
        parser.exit(2, f"error: {err}\n")
    report = write_scaling_report(rows, args.out, series_keys=args.series, prefix="extrapolation",
                                  title="Sequential extrapolation: success vs inference steps")
    print(report["markdown"].read_text())
    return report


if __name__ == "__main__":
    main()

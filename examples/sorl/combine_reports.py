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


def read_rows(paths: list[Path]) -> tuple[list[dict], list[str]]:
    """Rows of every ``scaling.csv``, numbers parsed back from text, and the setting columns (a sweep writes its
    run's settings before ``num_steps``: ``max_k_backprop``, ``q_loss_coef``, ``verifier``, ...)."""
    rows, settings = [], []
    for path in paths:
        with path.open(newline="") as file:
            reader = csv.DictReader(file)
            header = list(reader.fieldnames or [])
            settings += [c for c in header[:header.index("num_steps")] if c not in settings] if "num_steps" in header else []
            rows += [{k: _number(v) for k, v in row.items()} for row in reader]
    if not rows:
        raise ValueError(f"no sweep rows in {[str(p) for p in paths]}")
    return rows, settings


def mixed_settings(rows: list[dict], settings: list[str], series: list[str]) -> list[str]:
    """The setting columns outside ``series`` whose values differ within one series: averaging them would treat
    two configurations as seeds of one (rows that differ only by seed agree on every setting).

    >>> mixed_settings([{"max_k_backprop": 8, "verifier": v} for v in ("argmax", "lcb:1")], ["max_k_backprop",
    ...                "verifier"], ["max_k_backprop"])
    ['verifier']
    """
    mixed = []
    for column in (c for c in settings if c not in series):
        values: dict[tuple, set] = {}
        for row in (r for r in rows if r.get(column) not in (None, "")):  # a report written before the column has none
            values.setdefault(tuple(row.get(k) for k in series), set()).add(row[column])
        if any(len(v) > 1 for v in values.values()):
            mixed.append(column)
    return mixed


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
        rows, settings = read_rows(args.csv)
    except (OSError, ValueError) as err:  # a wrong path or an empty file: say so, no traceback
        parser.exit(2, f"error: {err}\n")
    mixed = mixed_settings(rows, settings, args.series)
    if mixed:
        parser.exit(2, f"error: the reports differ in {', '.join(mixed)} within one series; averaging them would "
                       f"treat two configurations as seeds of one. Add {'it' if len(mixed) == 1 else 'them'} to the "
                       f"series (--series {' '.join([*args.series, *mixed])}), or combine one value at a time\n")
    report = write_scaling_report(rows, args.out, series_keys=args.series, prefix="extrapolation",
                                  title="Sequential extrapolation: success vs inference steps")
    print(report["markdown"].read_text())
    return report


if __name__ == "__main__":
    main()

"""Aggregate a sweep of examples/sorl/train.py into the paper's table, a CSV and the success-vs-M plot.

    python examples/sorl/aggregate.py sweeps/paper                  # writes sweeps/paper/report/
    python examples/sorl/aggregate.py sweeps/paper --out results/   # elsewhere
    python examples/sorl/aggregate.py sweeps/paper --where loss.q_loss_coef=10 --out q10/   # one setting of a
                                                     # key swept beside the grid (mixing settings is refused)

Reads every run under the sweep directory; unfinished, failed and never-started runs are listed, not fatal.
See docs/sweeps.md. SORL: Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sorl_lab.paper_table import write_sweep_report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep_dir", type=Path, help="the sweep's hydra.sweep.dir")
    parser.add_argument("--out", type=Path, default=None, help="where to write (default: <sweep_dir>/report)")
    parser.add_argument("--where", nargs="+", default=[], metavar="KEY=VALUE",
                        help="only the runs whose overrides hold these (a key swept beside the grid)")
    args = parser.parse_args(argv)
    try:
        paths = write_sweep_report(args.sweep_dir, args.out, args.where)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    print(paths["table"].read_text())
    print("wrote " + ", ".join(str(p) for key, p in paths.items() if key != "runs"))


if __name__ == "__main__":
    main()

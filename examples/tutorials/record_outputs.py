"""Run the tutorials at the scale the site shows and record their output under ``docs/tutorials/output/``.

    python examples/tutorials/record_outputs.py                     # all three (several minutes on 2 CPU cores)
    python examples/tutorials/record_outputs.py train_and_scale     # one

Each ``<name>.txt`` starts with the command and the sha256 of the script that printed it; the test suite fails
when a tutorial changes and its recorded output does not (run this script again then).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
OUTPUT = ROOT / "docs/tutorials/output"
TUTORIALS = ("loss_in_your_loop", "actors_in_torchrl", "train_and_scale")
PLOTS = ROOT / "outputs/tutorials/train_and_scale/run/scaling"  # train_and_scale's default --out


def source_digest(name: str) -> str:
    """The first 12 hex digits of the sha256 of tutorial ``name``'s source."""
    return hashlib.sha256((HERE / f"{name}.py").read_bytes()).hexdigest()[:12]


def header(name: str) -> str:
    """The recorded output's first line, without the date and wall time that follow it."""
    return f"$ python examples/tutorials/{name}.py    # source sha256 {source_digest(name)}"


def record(name: str) -> Path:
    """Run tutorial ``name`` from the repository root with this checkout's package and write its stdout."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    start = time.perf_counter()
    run = subprocess.run([sys.executable, str(HERE / f"{name}.py")], cwd=ROOT, env=env, capture_output=True,
                         text=True, check=False)  # fmt: skip
    if run.returncode != 0:
        raise RuntimeError(f"{name} failed ({run.returncode}):\n{run.stderr[-3000:]}")
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")
    text = f"{header(name)}, run {when}, {time.perf_counter() - start:.0f} s on a 2-core CPU\n{run.stdout}"
    OUTPUT.mkdir(parents=True, exist_ok=True)
    path = OUTPUT / f"{name}.txt"
    path.write_text(text.replace(f"{ROOT}{os.sep}", ""))
    if name == "train_and_scale":
        for plot in PLOTS.glob("*.png"):
            shutil.copy(plot, OUTPUT / plot.name)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help=f"some of {', '.join(TUTORIALS)} (default: all)")
    names = parser.parse_args(argv).names or list(TUTORIALS)
    unknown = sorted(set(names) - set(TUTORIALS))
    if unknown:
        parser.error(f"unknown tutorials {unknown}; choose from {list(TUTORIALS)}")
    for name in names:
        print(f"recorded {record(name).relative_to(ROOT)}")


if __name__ == "__main__":
    main()

"""The section that ``benchmarks/gpu_check.sh`` appends to ``benchmarks/RESULTS.md``: its steps and figures.

Reads the check's log folder (``steps.tsv``: one line per step, name / outcome / seconds / log; the benchmarks'
``update_rate.md`` and ``latency.md``) and the ``+sweep=paper_gpu`` job's directory (its overrides, its ``time/``
metrics and its scaling report), and appends one dated section: the date, the GPU (``nvidia-smi``), torch and CUDA, the CPU
model and flags, the outcome and time of each step, then the figures of every step that wrote some.

    python benchmarks/gpu_check_report.py runs/gpu_check/<time> --job <job dir> --results benchmarks/RESULTS.md
    python benchmarks/gpu_check_report.py --one-job composed.yaml   # the dry run: the sweep is one job
"""

from __future__ import annotations

import argparse
import csv
import datetime
import platform
import subprocess
import sys
from pathlib import Path

import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_model  # noqa: E402  (not a package)


def gpu_name() -> str:
    """``nvidia-smi``'s name, driver and memory of each GPU, or why there is none."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total",
                              "--format=csv,noheader"], capture_output=True, text=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError) as err:
        return f"no GPU ({type(err).__name__}: nvidia-smi)"
    rows = [", ".join(cell.strip() for cell in line.split(",")) for line in out.stdout.strip().splitlines()]
    return "; ".join(f"{r} (name, driver, memory)" for r in rows) or "no GPU listed by nvidia-smi"


def read_steps(logs: Path) -> list[list[str]]:
    path = logs / "steps.tsv"
    return [line.split("\t") for line in path.read_text().splitlines() if line] if path.is_file() else []


def sweep_metrics(job: Path) -> dict[str, str]:
    """Every ``time/*`` metric in the job's CSV logs (``<logs>/<exp>/scalars/time/<name>.csv``: step, value)."""
    found: dict[str, str] = {}
    for path in sorted(job.glob("logs/*/scalars/time/*.csv")):
        with path.open() as f:
            rows = [r for r in csv.reader(f) if len(r) == 2]
        if rows:
            found[f"time/{path.stem}"] = ", ".join(f"{float(value):.4g} (step {step})" for step, value in rows)
    return found


def job_overrides(job: Path) -> str:
    path = job / ".hydra" / "overrides.yaml"
    return " ".join(yaml.safe_load(path.read_text())) if path.is_file() else "?"


def demoted(markdown: str) -> str:
    """``markdown`` with its headings four levels deep, below the section's own."""
    return "\n".join("#### " + line.lstrip("#").strip() if line.startswith("#") else line
                     for line in markdown.strip().splitlines())


def section(logs: Path, job: Path, dry_run: bool) -> str:
    steps = read_steps(logs)
    now = datetime.datetime.now(datetime.timezone.utc)
    lines = [
        f"## GPU check, {now:%Y-%m-%d %H:%M} UTC (`bash benchmarks/gpu_check.sh`{' --dry-run' if dry_run else ''})",
        "",
        f"GPU: {gpu_name()}. torch {torch.__version__} (CUDA {torch.version.cuda}), Python "
        f"{platform.python_version()}. CPU: {cpu_model()}. Logs: `{logs}`.",
        "",
        "| step | outcome | seconds |",
        "|---|---|---|",
        *(f"| {s[0]} | {s[1]} | {s[2]} |" for s in steps),
    ]
    for title, name, step in (("Update rate (`benchmarks/update_rate.py`)", "update_rate.md", "update-rate"),
                              ("Action latency (`benchmarks/latency.py`)", "latency.md", "latency")):
        path, log = logs / name, logs / f"{step}.log"
        if path.is_file():
            lines += ["", f"**{title}**", "", path.read_text().strip()]
        elif log.is_file() and (printed := [ln for ln in log.read_text().splitlines() if ln.startswith(("| ", "warm: "))]):
            lines += ["", f"**{title}**: the step ended before its table; what it printed:", "", "```",
                      *printed, "```"]
    metrics = sweep_metrics(job)
    report = job / "scaling" / "scaling.md"
    if metrics or report.is_file():
        sweep_s = next((s[2] for s in steps if s[0] == "sweep"), "?")
        lines += ["", f"**One `+sweep=paper_gpu` job**, {sweep_s} s in all (data generation, updates, the M x N "
                      f"grid); its overrides: `{job_overrides(job)}`", ""]
        lines += [f"- `{metric}` as logged: {values}" for metric, values in metrics.items()]
        if report.is_file():
            lines += ["", demoted(report.read_text())]
    return "\n".join(lines) + "\n"


def sweep_jobs(multirun_yaml: Path) -> list[tuple[str, ...]]:
    """The jobs that a sweep's composed config (``--cfg all``, or its ``multirun.yaml``) launches."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples" / "sorl"))
    from sorl_lab.sweep_runs import expected_jobs  # the studies' code, not the installed package

    return expected_jobs(multirun_yaml)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("logs", type=Path, nargs="?", help="the check's log folder (holds steps.tsv)")
    parser.add_argument("--job", type=Path, help="the +sweep=paper_gpu job's output directory")
    parser.add_argument("--results", type=Path, help="append the section to this file")
    parser.add_argument("--dry-run", action="store_true", help="say in the heading that nothing ran")
    parser.add_argument("--one-job", type=Path, metavar="YAML",
                        help="only check that the sweep composed in YAML (--cfg all) is exactly one job, and exit")
    args = parser.parse_args()
    if args.one_job is not None:
        jobs = sweep_jobs(args.one_job)
        print(f"{args.one_job}: {len(jobs)} job(s): {jobs}")
        raise SystemExit(0 if len(jobs) == 1 else f"the GPU check's sweep must be one job, not {len(jobs)}")
    if args.logs is None or args.job is None or args.results is None:
        parser.error("LOGS, --job and --results are needed (or --one-job)")
    if not (args.logs / "steps.tsv").is_file():
        parser.error(f"{args.logs / 'steps.tsv'} does not exist: not a gpu_check log folder")
    text = section(args.logs, args.job, args.dry_run)
    print(text)
    with args.results.open("a") as f:
        f.write("\n" + text)


if __name__ == "__main__":
    main()

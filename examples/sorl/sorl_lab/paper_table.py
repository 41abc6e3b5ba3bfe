"""A sweep's runs as the paper's table: success per environment (mean over its tasks), per M and N, over seeds.

Each finished run's ``scaling/scaling.csv`` gives one success rate per (M, N). For an environment, a seed's value
is the mean over the environment's tasks in the sweep, and only seeds with every one of those tasks finished
count (the others are listed as left out); the table shows the mean over those seeds and the 95% Student-t
interval of that mean (:func:`sorl_lab.seeds.t_interval`, clipped to [0, 1]) beside the published numbers
(:mod:`sorl_lab.published`). Written to ``out_dir``: ``table.md``, ``environments.csv``,
``tasks.csv`` (per task, over seeds) and ``success_vs_steps.png`` (one panel per environment, one line per N,
the published SORL number dashed). SORL: Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import csv
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sorl_lab.published import CITATION, PUBLISHED_SUCCESS, published_success
from sorl_lab.seeds import aggregate_seeds, plot_cells, write_cells_csv
from sorl_lab.sweep_runs import (
    FAILED,
    FINISHED,
    MISSING,
    SCALING_CSV,
    UNFINISHED,
    Run,
    find_runs,
)

__all__ = ["environment_cells", "run_rows", "write_sweep_report"]

ENV_KEYS = ["environment", "num_samples", "num_steps"]
GRID_KEYS = {"ogbench", "task_id", "task", "seed"}  # what one table's runs may differ in
TASK_KEYS = ["environment", "task_id", "num_samples", "num_steps"]


def run_rows(runs: Sequence[Run]) -> list[dict[str, Any]]:
    """One row per finished run and (M, N) cell of its scaling report: environment, task_id, seed, num_steps,
    num_samples, success_rate."""
    rows = []
    for run in (r for r in runs if r.status == FINISHED):
        with (run.directory / SCALING_CSV).open(newline="") as file:
            rows += [{"environment": run.environment, "task_id": run.task_id, "seed": run.seed,
                      "num_steps": int(row["num_steps"]), "num_samples": int(row["num_samples"]),
                      "success_rate": float(row["success_rate"])} for row in csv.DictReader(file)]
    return rows


def environment_cells(rows: Sequence[Mapping[str, Any]], tasks: Mapping[str, set[int]]
                      ) -> tuple[list[dict[str, Any]], list[str]]:
    """Per (environment, N, M): the seeds' task means aggregated over seeds, and why seeds were left out.

    ``tasks[environment]`` are the task ids a seed must have finished to count.

    Examples:
        >>> rows = [{"environment": "e", "task_id": t, "seed": s, "num_steps": 1, "num_samples": 1,
        ...          "success_rate": v} for t, s, v in ((1, 0, 1.0), (2, 0, 0.5), (1, 1, 0.0))]
        >>> cells, left_out = environment_cells(rows, {"e": {1, 2}})
        >>> cells[0]["mean"], cells[0]["n"], left_out
        (0.75, 1, ['e seed 1: tasks 2 not finished'])
    """
    by_seed: dict[tuple, dict[int, float]] = {}
    for row in rows:
        key = (row["environment"], row["seed"], row["num_samples"], row["num_steps"])
        by_seed.setdefault(key, {})[row["task_id"]] = row["success_rate"]
    seed_rows, left_out = [], {}
    for (env, seed, samples, steps), values in sorted(by_seed.items()):
        lacking = sorted(tasks[env] - values.keys())
        if lacking:
            left_out[(env, seed)] = f"{env} seed {seed}: tasks {', '.join(map(str, lacking))} not finished"
            continue
        seed_rows.append({"environment": env, "num_samples": samples, "num_steps": steps,
                          "success_rate": statistics.fmean(values.values())})
    return aggregate_seeds(seed_rows, ENV_KEYS), list(left_out.values())


def _percent(cell: Mapping[str, Any] | None) -> str:
    if cell is None:
        return ""
    text = f"{100 * cell['mean']:.0f}"
    return text if cell["n"] == 1 else f"{text} [{100 * cell['low']:.0f}, {100 * cell['high']:.0f}]"


def _table(cells: Sequence[Mapping[str, Any]], tasks: Mapping[str, set[int]], samples: int) -> list[str]:
    steps = sorted({c["num_steps"] for c in cells})
    lookup = {(c["environment"], c["num_steps"]): c for c in cells if c["num_samples"] == samples}
    title = "plain sampling (N = 1)" if samples == 1 else f"best-of-{samples}"
    lines = [f"## {title}", "", "| environment | tasks | seeds | " + " | ".join(f"M={m}" for m in steps)
             + " | paper SORL | paper FQL |", "|" + "---|" * (len(steps) + 5)]
    for env in sorted({c["environment"] for c in cells}):
        seeds = max((c["n"] for (e, _), c in lookup.items() if e == env), default=0)
        published = PUBLISHED_SUCCESS.get(env, {})
        ours = [_percent(lookup.get((env, m))) for m in steps]
        row = [env, len(tasks[env]), seeds, *ours, published.get("SORL", ""), published.get("FQL", "")]
        lines.append("| " + " | ".join(map(str, row)) + " |")
    return lines + [""]


def _run_lines(runs: Sequence[Run], swept: set[str]) -> list[str]:
    keys = swept | {"ogbench", "task_id", "seed"}  # what names a job, and what a relaunch command needs
    counts = {status: sum(r.status == status for r in runs) for status in (FINISHED, UNFINISHED, FAILED, MISSING)}
    lines = ["## Runs", "", ", ".join(f"{n} {status}" for status, n in counts.items() if n) + ".", ""]
    for run in (r for r in runs if r.status != FINISHED):
        name = " ".join(o for o in run.overrides if o.partition("=")[0].lstrip("+~") in keys)
        where = "" if run.directory is None else f" `{run.directory}`"
        why = {UNFINISHED: f"latest checkpoint at step {run.step} (stopped, or still running)",
               FAILED: "no checkpoint and no scaling report: see its train.log",
               MISSING: "never started"}[run.status]
        lines.append(f"- {run.status}: `{name}`: {why}{where}")
    return lines


def _swept_keys(runs: Sequence[Run]) -> set[str]:
    """The override keys whose value differs between the sweep's jobs (``ogbench``, ``task_id``, ``seed``)."""
    values: dict[str, set[str]] = {}
    for run in runs:
        for item in run.overrides:
            key, _, value = item.partition("=")
            values.setdefault(key.lstrip("+~"), set()).add(value)
    return {key for key, seen in values.items() if len(seen) > 1}


def write_sweep_report(sweep_dir: str | Path, out_dir: str | Path | None = None,
                       where: Sequence[str] = ()) -> dict[str, Any]:
    """Aggregate every run under ``sweep_dir`` (those whose overrides hold each ``key=value`` of ``where``) into
    ``out_dir`` (default ``<sweep_dir>/report``).

    Returns the paths written (``table``, ``environments_csv``, ``tasks_csv``, ``plot``; only ``table`` when no
    run has finished) and the ``runs``. Raises ``FileNotFoundError`` when ``sweep_dir`` holds no run (or none
    matches ``where``), and ``ValueError`` when the runs differ in a key besides task and seed (a key swept beside
    the grid): one table would average its settings as if they were seeds.

    Examples:
        >>> # paths = write_sweep_report("sweeps/paper"); print(paths["table"].read_text())
    """
    sweep_dir = Path(sweep_dir)
    out = Path(out_dir) if out_dir is not None else sweep_dir / "report"
    runs = find_runs(sweep_dir)
    if not runs:
        raise FileNotFoundError(f"{sweep_dir}: no runs (no .hydra/config.yaml below it, no multirun.yaml)")
    runs = [r for r in runs if all(r.override(key) == value for key, _, value in (w.partition("=") for w in where))]
    if not runs:
        raise FileNotFoundError(f"{sweep_dir}: no run has {' '.join(where)}")
    keys = {item.partition("=")[0].lstrip("+~") for run in runs for item in run.overrides} - GRID_KEYS
    extra = sorted(k for k in keys if len({r.override(k) for r in runs}) > 1)  # a run without the key counts too
    if extra:
        values = {key: sorted({r.override(key) for r in runs} - {None}) or ["<unset>"] for key in extra}
        raise ValueError(f"{sweep_dir}: the runs differ in {', '.join(extra)} besides task and seed, so one table "
                         "would average those settings as if they were seeds; report one setting at a time, e.g. "
                         + " ".join(f"--where {key}={vals[0]}" for key, vals in values.items()))
    out.mkdir(parents=True, exist_ok=True)
    tasks: dict[str, set[int]] = {}
    for run in runs:
        if run.environment is not None and run.task_id is not None:
            tasks.setdefault(run.environment, set()).add(run.task_id)
    rows = run_rows(runs)
    cells, left_out = environment_cells(rows, tasks)
    lines = [f"# SORL sweep `{sweep_dir}`", "",
             "Success (%) per environment: each seed's value is the mean over the environment's tasks; shown is "
             "the mean over seeds [95% Student-t interval] (seeds: how many). Published: " + CITATION + ".", ""]
    for samples in sorted({c["num_samples"] for c in cells}):
        lines += _table(cells, tasks, samples)
    if left_out:
        lines += ["Seeds left out of an environment's mean (not every task finished):", ""]
        lines += [f"- {reason}" for reason in left_out] + [""]
    lines += _run_lines(runs, _swept_keys(runs))
    paths: dict[str, Any] = {"table": out / "table.md", "runs": runs}
    paths["table"].write_text("\n".join(lines) + "\n")
    if cells:
        for cell in cells:
            cell["paper_sorl"] = published_success(cell["environment"])
        paths["environments_csv"] = write_cells_csv(cells, out / "environments.csv", [*ENV_KEYS, "paper_sorl"])
        paths["tasks_csv"] = write_cells_csv(aggregate_seeds(rows, TASK_KEYS), out / "tasks.csv", TASK_KEYS)
        reference = {c["environment"]: c["paper_sorl"] for c in cells if c["paper_sorl"] is not None}
        paths["plot"] = plot_cells(cells, out / "success_vs_steps.png", series_keys=["num_samples", "environment"],
                                   title="SORL sweep: success vs M (mean over tasks, then seeds)", reference=reference,
                                   reference_label="paper SORL")
    return paths

"""Test-time scaling sweeps: evaluate a policy over sampling steps M x best-of-N and report CSV, markdown, PNG.

SORL (Espinosa-Dice et al., 2025, arXiv 2505.22866) scales test-time compute two ways: more shortcut sampling steps
``M`` and best-of-``N`` candidate selection with the critic. A sweep row is a plain dict such as
``{"num_steps": 4, "num_samples": 16, "success_rate": 0.9, "return_mean": -40.0, "latency_ms_per_state": 1.3}``;
:func:`run_scaling_sweep` produces them from :func:`~torchrl_sorl.evaluation.evaluate_policy`. An M may also be an
adaptive rule (``"adaptive:agree:0.05"``, :mod:`torchrl_sorl.modules.adaptive`: M chosen per state); its rows say
the mean steps and network evaluations per state it used, as every row does (``steps_per_state_mean``,
``evaluations_per_state_mean``; for a fixed cell M and ``M N`` plus best-of-N's critic calls,
:func:`~torchrl_sorl.modules.adaptive.fixed_cell_compute`). :func:`choose_cell` picks the best cell within a
latency budget (anytime inference).
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

from torchrl_sorl.evaluation import Policy, evaluate_policy
from torchrl_sorl.modules.adaptive import AdaptiveSteps, fixed_cell_compute, step_entry, step_name

__all__ = ["Cell", "choose_cell", "read_scaling_rows", "run_scaling_sweep", "write_scaling_report"]

logger = logging.getLogger(__name__)

STEPS_KEY = "num_steps"
SAMPLES_KEY = "num_samples"
SUCCESS_KEY = "success_rate"
LATENCY_KEY = "latency_ms_per_state"
#: The median wall time of one policy call on the env's batch (``evaluate_policy``): what a latency budget reads.
CALL_LATENCY_KEY = "latency_ms_per_call"
STEPS_USED_KEY = "steps_per_state_mean"
EVALUATIONS_KEY = "evaluations_per_state_mean"


def run_scaling_sweep(
    make_policy: Callable[[int | AdaptiveSteps, int], Policy],
    env: EnvBase,
    *,
    num_steps: Iterable[int | str | AdaptiveSteps] = (1, 2, 4, 8, 16),
    num_samples: Iterable[int] = (1, 4, 16, 32),
    num_episodes: int,
    seed: int | None = 0,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    extra: Mapping[str, Any] | None = None,
    num_critics: int | None = None,
) -> list[dict[str, Any]]:
    """Evaluate ``make_policy(M, N)`` for every M in ``num_steps`` and N in ``num_samples``.

    Every configuration is evaluated with the same ``seed`` (same initial states: a paired comparison). ``extra``
    entries (e.g. ``{"max_k_backprop": 2}``) are copied into every row. An entry of ``num_steps`` may be an adaptive
    rule (its text form, :func:`~torchrl_sorl.modules.adaptive.step_entry`; ``make_policy`` gets the parsed
    :class:`~torchrl_sorl.modules.adaptive.AdaptiveSteps` and the row its text): it is evaluated at N = 1 only.
    Each row has ``steps_per_state_mean`` and ``evaluations_per_state_mean``: what the policy reported, else (a
    fixed cell) :func:`~torchrl_sorl.modules.adaptive.fixed_cell_compute` with ``num_critics`` Q members
    (``None``: unknown, so a best-of-N row has no evaluation count).

    >>> from torchrl.envs.utils import RandomPolicy
    >>> from torchrl_sorl.envs import make_ogbench_env
    >>> env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0")
    >>> rows = run_scaling_sweep(lambda m, n: RandomPolicy(env.action_spec), env,
    ...                          num_steps=(1, 2), num_samples=(1,), num_episodes=1)
    >>> [(r["num_steps"], r["num_samples"]) for r in rows]
    [(1, 1), (2, 1)]
    """
    entries = [step_entry(m) for m in num_steps]
    rows = []
    for samples in num_samples:
        for steps in entries:
            adaptive = isinstance(steps, AdaptiveSteps)
            if adaptive and samples != 1:
                logger.info("scaling sweep: %s acts at N = 1 only; skipping N=%d", steps.name, samples)
                continue
            metrics = evaluate_policy(
                make_policy(steps, samples),
                env,
                num_episodes=num_episodes,
                exploration_type=exploration_type,
                seed=seed,
            )
            compute = {}
            if not adaptive:
                used, evaluations = fixed_cell_compute(steps, samples, num_critics or 0)
                compute = {STEPS_USED_KEY: used, **({EVALUATIONS_KEY: evaluations}
                                                    if samples == 1 or num_critics is not None else {})}
            label = step_name(steps)
            row = {**(extra or {}), STEPS_KEY: label, SAMPLES_KEY: samples, **compute, **metrics}
            logger.info("scaling sweep M=%s N=%d: %s", label, samples, metrics)
            rows.append(row)
    return rows


def _steps_order(steps: Any) -> tuple[int, Any]:
    """Fixed M's first, in order, then adaptive rules by name (a report's M column mixes them)."""
    return (0, steps) if isinstance(steps, int) else (1, str(steps))


def _columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    return list(dict.fromkeys(key for row in rows for key in row))


def _format(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "" if value is None else str(value)


def _series_label(series: tuple[Any, ...], series_keys: Sequence[str]) -> str:
    return ", ".join(f"{key}={value}" for key, value in zip(series_keys, series, strict=True))


def _aggregate(
    rows: Sequence[Mapping[str, Any]], series_keys: Sequence[str]
) -> dict[tuple[Any, ...], dict[int, dict[str, float]]]:
    """Mean success, latency (and the compute columns, where every row of a group has them) per series and M
    (rows repeated over seeds are averaged)."""
    grouped: dict[tuple[Any, ...], dict[int, list[Mapping[str, Any]]]] = {}
    for row in rows:
        series = tuple(row[key] for key in series_keys)
        grouped.setdefault(series, {}).setdefault(row[STEPS_KEY], []).append(row)
    keys = (SUCCESS_KEY, LATENCY_KEY, STEPS_USED_KEY, EVALUATIONS_KEY)
    return {
        series: {
            steps: {
                key: sum(float(r[key]) for r in group) / len(group)
                for key in keys if all(r.get(key) not in (None, "") for r in group)
            }
            for steps, group in sorted(by_steps.items(), key=lambda item: _steps_order(item[0]))
        }
        for series, by_steps in sorted(grouped.items())
    }


def _markdown(
    rows: Sequence[Mapping[str, Any]],
    table: dict[tuple[Any, ...], dict[int, dict[str, float]]],
    series_keys: Sequence[str],
    title: str | None,
) -> str:
    steps = sorted({m for by_steps in table.values() for m in by_steps}, key=_steps_order)
    header = ["M"] + [_series_label(series, series_keys) for series in table]
    lines = [f"# {title}", ""] if title else []
    lines += [
        f"Success rate by sampling steps M (rows) and {', '.join(series_keys)} (columns).",
        "",
    ]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for m in steps:
        cells = [
            _format(by_steps[m][SUCCESS_KEY]) if m in by_steps else ""
            for by_steps in table.values()
        ]
        lines.append("| " + " | ".join([str(m), *cells]) + " |")
    columns = _columns(rows)
    lines += [
        "",
        "All results.",
        "",
        "| " + " | ".join(columns) + " |",
        "|" + "---|" * len(columns),
    ]
    for row in rows:
        lines.append("| " + " | ".join(_format(row.get(c)) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def _plot(
    table: dict[tuple[Any, ...], dict[int, dict[str, float]]],
    series_keys: Sequence[str],
    x_key: str,
    path: Path,
    title: str | None,
) -> None:
    from matplotlib.figure import Figure  # Agg canvas, no pyplot global state
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fig = Figure(figsize=(6, 4), layout="constrained")
    ax = fig.subplots()
    for series, by_steps in table.items():
        fixed = [m for m in by_steps if isinstance(m, int)]
        x = fixed if x_key == STEPS_KEY else [by_steps[m].get(x_key, math.nan) for m in fixed]
        y = [by_steps[m][SUCCESS_KEY] for m in fixed]
        line = ax.plot(x, y, marker="o", label=_series_label(series, series_keys))[0]
        if x_key != STEPS_KEY:
            for m, xi, yi in zip(fixed, x, y, strict=True):
                ax.annotate(
                    f"M={m}", (xi, yi), textcoords="offset points", xytext=(3, 3), fontsize=7
                )
        # adaptive rules: one star each, at the steps / latency / evaluations they used on average
        for m in (m for m in by_steps if not isinstance(m, int)):
            xi = by_steps[m].get(STEPS_USED_KEY if x_key == STEPS_KEY else x_key)
            if xi is not None:
                ax.plot([xi], [by_steps[m][SUCCESS_KEY]], marker="*", markersize=10, color=line.get_color())
                ax.annotate(str(m).removeprefix("adaptive:"), (xi, by_steps[m][SUCCESS_KEY]),
                            textcoords="offset points", xytext=(3, -9), fontsize=7)
    if x_key == STEPS_KEY:
        all_steps = sorted({m for by_steps in table.values() for m in by_steps if isinstance(m, int)})
        ax.set_xscale("log", base=2)
        ax.set_xticks(all_steps, [str(m) for m in all_steps])
        ax.set_xlabel("sampling steps M (adaptive rules: mean steps per state)")
    else:
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("action latency per state (ms)" if x_key == LATENCY_KEY
                      else "network evaluations per state (mean)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.savefig(path, dpi=120)


def write_scaling_report(
    rows: Sequence[Mapping[str, Any]],
    out_dir: str | Path,
    *,
    series_keys: Sequence[str] = (SAMPLES_KEY,),
    title: str | None = None,
    prefix: str = "scaling",
) -> dict[str, Path]:
    """Write ``<prefix>.csv``, ``<prefix>.md`` and two PNG plots of a sweep into ``out_dir`` (three with
    ``evaluations_per_state_mean`` in every row).

    Rows need ``num_steps``, ``success_rate``, ``latency_ms_per_state`` and the ``series_keys`` (one plotted line
    per distinct combination, e.g. ``("max_k_backprop", "num_samples")`` for the extrapolation experiment);
    every other entry goes to the CSV and the full markdown table. Rows repeated over seeds are averaged in the
    plots and the success pivot table. Plots: success vs M (log2 axis), success vs latency (log axis) and
    (``evaluations_plot``) success vs network evaluations per state; adaptive rules are stars at the mean steps,
    latency or evaluations they used.

    >>> import tempfile
    >>> rows = [{"num_steps": m, "num_samples": 1, "success_rate": 0.1 * m, "latency_ms_per_state": 0.5 * m}
    ...         for m in (1, 2, 4)]
    >>> sorted(write_scaling_report(rows, tempfile.mkdtemp()))
    ['csv', 'latency_plot', 'markdown', 'steps_plot']
    """
    if not rows:
        raise ValueError("no sweep rows to report")
    required = [STEPS_KEY, SUCCESS_KEY, LATENCY_KEY, *series_keys]
    for i, row in enumerate(rows):
        missing = [key for key in required if key not in row]
        if missing:
            raise KeyError(f"sweep row {i} lacks {missing}: {dict(row)}")
        if not all(math.isfinite(float(row[key])) for key in (SUCCESS_KEY, LATENCY_KEY)):
            raise ValueError(f"sweep row {i} has a non-finite success rate or latency: {dict(row)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "csv": out / f"{prefix}.csv",
        "markdown": out / f"{prefix}.md",
        "steps_plot": out / f"{prefix}_success_vs_steps.png",
        "latency_plot": out / f"{prefix}_success_vs_latency.png",
    }
    with paths["csv"].open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=_columns(rows))
        writer.writeheader()
        writer.writerows(rows)
    table = _aggregate(rows, series_keys)
    paths["markdown"].write_text(_markdown(rows, table, series_keys, title))
    _plot(table, series_keys, STEPS_KEY, paths["steps_plot"], title)
    _plot(table, series_keys, LATENCY_KEY, paths["latency_plot"], title)
    if all(row.get(EVALUATIONS_KEY) not in (None, "") for row in rows):
        paths["evaluations_plot"] = out / f"{prefix}_success_vs_evaluations.png"
        _plot(table, series_keys, EVALUATIONS_KEY, paths["evaluations_plot"], title)
    logger.info("wrote scaling report to %s", out)
    return paths


def read_scaling_rows(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a report's CSV (``scaling.csv``), M and N as ints (an adaptive M stays its text), other
    numbers as floats.

    >>> import tempfile
    >>> rows = [{"num_steps": 2, "num_samples": 1, "success_rate": 0.5, "latency_ms_per_state": 1.0}]
    >>> read_scaling_rows(write_scaling_report(rows, tempfile.mkdtemp())["csv"])[0]["num_steps"]
    2
    """
    def value(text: str) -> Any:
        for kind in (int, float):
            try:
                return kind(text)
            except ValueError:
                pass
        return text

    with Path(path).open(newline="") as file:
        return [{key: value(text) for key, text in row.items()} for row in csv.DictReader(file)]


@dataclass(frozen=True)
class Cell:
    """One (M, N) cell of a report: its success rate and latency (the mean over its rows, e.g. over seeds)."""

    num_steps: int | str
    num_samples: int
    success_rate: float
    latency_ms: float


def choose_cell(rows: Sequence[Mapping[str, Any]], budget_ms: float, *, latency_key: str = CALL_LATENCY_KEY,
                fixed_only: bool = False) -> Cell:
    """The (M, N) cell with the highest success whose latency fits ``budget_ms`` (ties: the lower latency, then
    the smaller N and M): anytime inference from a measured report.

    ``rows`` are a report's (:func:`run_scaling_sweep`'s, or :func:`read_scaling_rows` of its CSV); a cell's rows
    (seeds) are averaged. ``latency_key``: ``latency_ms_per_call`` (default: the median wall time of one call on
    the sweep env's batch, ``eval.num_envs`` states) or ``latency_ms_per_state`` (the mean per state; reports
    written before the per-call column have only this one). ``fixed_only`` leaves adaptive rules out (an export
    needs a fixed M). A budget below every cell raises ``ValueError`` naming the fastest cell's latency.

    >>> rows = [{"num_steps": m, "num_samples": 1, "success_rate": s, "latency_ms_per_call": m / 2}
    ...         for m, s in ((1, 0.2), (2, 0.6), (4, 0.9))]
    >>> choose_cell(rows, budget_ms=1.5)
    Cell(num_steps=2, num_samples=1, success_rate=0.6, latency_ms=1.0)
    """
    if not (isinstance(budget_ms, (int, float)) and budget_ms > 0):
        raise ValueError(f"budget_ms must be a number > 0, got {budget_ms!r}.")
    cells: dict[tuple[Any, int], list[Mapping[str, Any]]] = {}
    for i, row in enumerate(rows):
        missing = [key for key in (STEPS_KEY, SAMPLES_KEY, SUCCESS_KEY, latency_key) if row.get(key) in (None, "")]
        if missing:
            raise KeyError(f"report row {i} lacks {missing} (it has {sorted(row)}); a report without "
                           f"{CALL_LATENCY_KEY} can be read with latency_key={LATENCY_KEY!r}")
        if fixed_only and not isinstance(row[STEPS_KEY], int):
            continue
        cells.setdefault((row[STEPS_KEY], int(row[SAMPLES_KEY])), []).append(row)
    if not cells:
        raise ValueError("the report has no " + ("fixed-M " if fixed_only else "") + "cells to choose from.")
    found = [Cell(m, n, sum(float(r[SUCCESS_KEY]) for r in group) / len(group),
                  sum(float(r[latency_key]) for r in group) / len(group)) for (m, n), group in cells.items()]
    fits = [cell for cell in found if cell.latency_ms <= budget_ms]
    if not fits:
        fastest = min(found, key=lambda c: c.latency_ms)
        raise ValueError(f"budget_ms={budget_ms:g} is below every cell's {latency_key}: the fastest is "
                         f"M={fastest.num_steps}, N={fastest.num_samples} at {fastest.latency_ms:.4g} ms.")
    return min(fits, key=lambda c: (-c.success_rate, c.latency_ms, c.num_samples, _steps_order(c.num_steps)))

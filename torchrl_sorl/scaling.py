"""Test-time scaling sweeps: evaluate a policy over sampling steps M x best-of-N and report CSV, markdown, PNG.

SORL (Espinosa-Dice et al., 2025, arXiv 2505.22866) scales test-time compute two ways: more shortcut sampling steps
``M`` and best-of-``N`` candidate selection with the critic. A sweep row is a plain dict such as
``{"num_steps": 4, "num_samples": 16, "success_rate": 0.9, "return_mean": -40.0, "latency_ms_per_state": 1.3}``;
:func:`run_scaling_sweep` produces them from :func:`~torchrl_sorl.evaluation.evaluate_policy`.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

from torchrl_sorl.evaluation import Policy, evaluate_policy

__all__ = ["run_scaling_sweep", "write_scaling_report"]

logger = logging.getLogger(__name__)

STEPS_KEY = "num_steps"
SAMPLES_KEY = "num_samples"
SUCCESS_KEY = "success_rate"
LATENCY_KEY = "latency_ms_per_state"


def run_scaling_sweep(
    make_policy: Callable[[int, int], Policy],
    env: EnvBase,
    *,
    num_steps: Iterable[int] = (1, 2, 4, 8, 16),
    num_samples: Iterable[int] = (1, 4, 16, 32),
    num_episodes: int,
    seed: int | None = 0,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    extra: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Evaluate ``make_policy(M, N)`` for every M in ``num_steps`` and N in ``num_samples``.

    Every configuration is evaluated with the same ``seed`` (same initial states: a paired comparison). ``extra``
    entries (e.g. ``{"max_k_backprop": 2}``) are copied into every row.

    >>> from torchrl.envs.utils import RandomPolicy
    >>> from torchrl_sorl.envs import make_ogbench_env
    >>> env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0")
    >>> rows = run_scaling_sweep(lambda m, n: RandomPolicy(env.action_spec), env,
    ...                          num_steps=(1, 2), num_samples=(1,), num_episodes=1)
    >>> [(r["num_steps"], r["num_samples"]) for r in rows]
    [(1, 1), (2, 1)]
    """
    rows = []
    for samples in num_samples:
        for steps in num_steps:
            metrics = evaluate_policy(
                make_policy(steps, samples),
                env,
                num_episodes=num_episodes,
                exploration_type=exploration_type,
                seed=seed,
            )
            row = {**(extra or {}), STEPS_KEY: steps, SAMPLES_KEY: samples, **metrics}
            logger.info("scaling sweep M=%d N=%d: %s", steps, samples, metrics)
            rows.append(row)
    return rows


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
    """Mean success and latency per series and M (rows repeated over seeds are averaged)."""
    grouped: dict[tuple[Any, ...], dict[int, list[Mapping[str, Any]]]] = {}
    for row in rows:
        series = tuple(row[key] for key in series_keys)
        grouped.setdefault(series, {}).setdefault(row[STEPS_KEY], []).append(row)
    return {
        series: {
            steps: {
                key: sum(float(r[key]) for r in group) / len(group)
                for key in (SUCCESS_KEY, LATENCY_KEY)
            }
            for steps, group in sorted(by_steps.items())
        }
        for series, by_steps in sorted(grouped.items())
    }


def _markdown(
    rows: Sequence[Mapping[str, Any]],
    table: dict[tuple[Any, ...], dict[int, dict[str, float]]],
    series_keys: Sequence[str],
    title: str | None,
) -> str:
    steps = sorted({m for by_steps in table.values() for m in by_steps})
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
        steps = list(by_steps)
        x = steps if x_key == STEPS_KEY else [by_steps[m][LATENCY_KEY] for m in steps]
        y = [by_steps[m][SUCCESS_KEY] for m in steps]
        ax.plot(x, y, marker="o", label=_series_label(series, series_keys))
        if x_key == LATENCY_KEY:
            for m, xi, yi in zip(steps, x, y, strict=True):
                ax.annotate(
                    f"M={m}", (xi, yi), textcoords="offset points", xytext=(3, 3), fontsize=7
                )
    if x_key == STEPS_KEY:
        all_steps = sorted({m for by_steps in table.values() for m in by_steps})
        ax.set_xscale("log", base=2)
        ax.set_xticks(all_steps, [str(m) for m in all_steps])
        ax.set_xlabel("sampling steps M")
    else:
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("action latency per state (ms)")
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
    """Write ``<prefix>.csv``, ``<prefix>.md`` and two PNG plots of a sweep into ``out_dir``.

    Rows need ``num_steps``, ``success_rate``, ``latency_ms_per_state`` and the ``series_keys`` (one plotted line
    per distinct combination, e.g. ``("max_k_backprop", "num_samples")`` for the extrapolation experiment);
    every other entry goes to the CSV and the full markdown table. Rows repeated over seeds are averaged in the
    plots and the success pivot table. Plots: success vs M (log2 axis) and success vs latency (log axis).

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
    logger.info("wrote scaling report to %s", out)
    return paths

"""Results over several seeds: mean and 95% Student-t interval per cell, as a CSV, markdown table and plot.

Used by the matched-budget studies (``examples/sorl/study.py``) on the rows that
:func:`torchrl_sorl.scaling.run_scaling_sweep` writes, one row per (seed, M, N), and by the sweep report
(:mod:`sorl_lab.paper_table`). SORL, arXiv 2505.22866.
"""

from __future__ import annotations

import csv
import math
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["aggregate_seeds", "cells_table", "chance_of_harm", "fisher_exact", "plot_cells", "t_interval",
           "wilson_interval", "write_cells_csv", "write_seed_report"]

# two-sided 95% quantiles of Student's t, by degrees of freedom (beyond 30 the normal 1.96 is within 4%)
_T_975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
          2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
          2.045, 2.042)


def t_interval(values: Sequence[float]) -> tuple[float, float]:
    """Mean and half-width of the 95% Student-t interval of the mean (half-width 0 for one value).

    Examples:
        >>> mean, half = t_interval([0.0, 0.5, 1.0])
        >>> round(mean, 3), round(half, 3)
        (0.5, 1.242)
    """
    if not values:
        raise ValueError("t_interval needs at least one value")
    mean = statistics.fmean(values)
    if len(values) == 1:
        return mean, 0.0
    df = len(values) - 1
    quantile = _T_975[df - 1] if df <= len(_T_975) else 1.96
    return mean, quantile * statistics.stdev(values) / math.sqrt(len(values))


def wilson_interval(rate: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95% Wilson score interval ``(low, high)`` of a success rate over ``n`` episodes (Wilson, 1927): one
    cell of one run, where the Student-t interval over seeds does not apply.

    Examples:
        >>> [round(x, 3) for x in wilson_interval(0.9, 50)]
        [0.786, 0.957]
    """
    if n < 1 or not 0.0 <= rate <= 1.0:
        raise ValueError(f"wilson_interval needs n >= 1 and a rate in [0, 1], got {rate}, {n}")
    centre = (rate + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(rate * (1 - rate) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def harm_counts(rate: float, n: int, cells: int) -> list[float]:
    """The distribution of how many of ``cells`` cells noise alone "harms" for a rule that does not hurt:
    ``cells`` success rates, each over ``n`` episodes of a policy whose true success is ``rate`` (a rule that acts
    like N = 1), compared with the 95% Wilson interval of one more such rate (the N = 1 cell they share). Entry k
    is the probability that exactly k cells fall below that interval's low end; exact binomial sums, the N = 1
    count summed over.

    Examples:
        >>> [round(x, 4) for x in harm_counts(0.5, 1, 2)]  # by hand: 1 - p + p^3, 2 p^2 (1 - p), p^3
        [0.625, 0.25, 0.125]
    """
    pmf = [math.comb(n, k) * rate**k * (1 - rate) ** (n - k) for k in range(n + 1)]
    counts = [0.0] * (cells + 1)
    for a, p_a in enumerate(pmf):
        low = wilson_interval(a / n, n)[0]
        below = sum(p for b, p in enumerate(pmf) if b / n < low)
        for k in range(cells + 1):
            counts[k] += p_a * math.comb(cells, k) * below**k * (1 - below) ** (cells - k)
    return counts


def chance_of_harm(rate: float, n: int, cells: int) -> tuple[float, float]:
    """:func:`harm_counts`' expected number of harmed cells, and the probability that none is.

    Examples:
        >>> [round(x, 4) for x in chance_of_harm(0.5, 1, 2)]  # by hand: 2 p (1 - p) and 1 - p + p^3
        [0.5, 0.625]
    """
    counts = harm_counts(rate, n, cells)
    return sum(k * p for k, p in enumerate(counts)), counts[0]


def fisher_exact(a: int, b: int, c: int, d: int) -> tuple[float, float]:
    """Fisher's exact test of the 2 x 2 table ``[[a, b], [c, d]]`` (rows: two groups; columns: event, no event).

    Returns the two-sided p (every table with the same margins that is at most as likely as this one) and the
    one-sided p that the first group has the event more often (``a`` or more). Fisher (1935); the counts are
    small (runs), so the hypergeometric sums are exact.

    Examples:
        >>> [round(p, 4) for p in fisher_exact(3, 1, 1, 3)]  # the lady tasting tea
        [0.4857, 0.2429]
    """
    if min(a, b, c, d) < 0:
        raise ValueError(f"fisher_exact needs counts >= 0, got {(a, b, c, d)}")
    row, col, n = a + b, a + c, a + b + c + d
    low, high = max(0, col - (c + d)), min(row, col)

    def prob(x: int) -> float:
        return math.comb(row, x) * math.comb(n - row, col - x) / math.comb(n, col)

    observed = prob(a)
    two_sided = sum(prob(x) for x in range(low, high + 1) if prob(x) <= observed * (1 + 1e-9))
    return min(1.0, two_sided), min(1.0, sum(prob(x) for x in range(a, high + 1)))


def aggregate_seeds(
    rows: Sequence[Mapping[str, Any]], group_keys: Sequence[str], value_key: str = "success_rate",
    bounds: tuple[float, float] | None = (0.0, 1.0),
) -> list[dict[str, Any]]:
    """One row per distinct ``group_keys`` value: ``mean``, ``low``, ``high`` (95% interval clipped to
    ``bounds``), ``n`` and the per-seed ``values`` in row order.

    Examples:
        >>> rows = [{"variant": "a", "num_steps": 1, "success_rate": s} for s in (0.8, 1.0, 0.9)]
        >>> cell = aggregate_seeds(rows, ["variant", "num_steps"])[0]
        >>> cell["n"], round(cell["mean"], 2), cell["high"]
        (3, 0.9, 1.0)
    """
    groups: dict[tuple, list[float]] = {}
    for row in rows:
        missing = [k for k in (*group_keys, value_key) if k not in row]
        if missing:
            raise KeyError(f"row lacks {missing}: {dict(row)}")
        groups.setdefault(tuple(row[k] for k in group_keys), []).append(float(row[value_key]))
    cells = []
    for key, values in groups.items():
        mean, half = t_interval(values)
        low, high = mean - half, mean + half
        if bounds is not None:
            low, high = max(low, bounds[0]), min(high, bounds[1])
        cells.append({**dict(zip(group_keys, key, strict=True)), "mean": mean, "low": low, "high": high,
                      "n": len(values), "values": values})
    return cells


def _cell_text(cell: Mapping[str, Any] | None) -> str:
    if cell is None:
        return ""
    if cell["n"] == 1:
        return f"{cell['mean']:.2f}"
    return f"{cell['mean']:.2f} [{cell['low']:.2f}, {cell['high']:.2f}]"


def _grid(cells: Sequence[Mapping[str, Any]], series_keys: Sequence[str], x_key: str) -> tuple[list, list, dict]:
    """The series (tuples of ``series_keys`` values, first-seen order), the sorted x values, and the cell of each."""
    series = list(dict.fromkeys(tuple(c[k] for k in series_keys) for c in cells))
    xs = sorted({c[x_key] for c in cells})
    return series, xs, {(tuple(c[k] for k in series_keys), c[x_key]): c for c in cells}


def write_cells_csv(cells: Sequence[Mapping[str, Any]], path: str | Path, keys: Sequence[str]) -> Path:
    """Write ``cells`` (from :func:`aggregate_seeds`) as a CSV: ``keys``, then ``mean``, ``low``, ``high``, ``n``
    and the per-seed ``values`` separated by spaces; other entries of the cells are left out.

    Examples:
        >>> import tempfile
        >>> cells = aggregate_seeds([{"v": "a", "success_rate": s} for s in (0.5, 1.0)], ["v"])
        >>> path = write_cells_csv(cells, Path(tempfile.mkdtemp()) / "c.csv", ["v"])
        >>> path.read_text().splitlines()[1]
        'a,0.75,0.0,1.0,2,0.5 1'
    """
    path = Path(path)
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=[*keys, "mean", "low", "high", "n", "values"], extrasaction="ignore")
        writer.writeheader()
        for cell in cells:
            writer.writerow({**cell, "values": " ".join(f"{v:g}" for v in cell["values"])})
    return path


def cells_table(
    cells: Sequence[Mapping[str, Any]], *, series_keys: Sequence[str], x_key: str = "num_steps",
    series_as_rows: bool = False,
) -> list[str]:
    """A markdown table of ``cells``, "mean [low, high]" each: rows ``x_key`` and a column per series, or with
    ``series_as_rows`` a row per series (a column per key) and a column per ``x_key`` value (for many series).

    Examples:
        >>> cells = aggregate_seeds([{"v": "a", "num_steps": m, "success_rate": 0.5} for m in (1, 2)], ["v", "num_steps"])
        >>> cells_table(cells, series_keys=["v"], series_as_rows=True)[-1]
        '| a | 0.50 | 0.50 |'
    """
    series, xs, lookup = _grid(cells, series_keys, x_key)
    if series_as_rows:
        header = [*series_keys, *(f"{x_key}={x}" for x in xs)]
        body = [[*map(str, s), *(_cell_text(lookup.get((s, x))) for x in xs)] for s in series]
    else:
        header = [x_key] + [", ".join(f"{k}={v}" for k, v in zip(series_keys, s, strict=True)) for s in series]
        body = [[str(x)] + [_cell_text(lookup.get((s, x))) for s in series] for x in xs]
    return ["| " + " | ".join(row) + " |" for row in [header, ["---"] * len(header), *body]]


def write_seed_report(
    cells: Sequence[Mapping[str, Any]],
    out_dir: str | Path,
    *,
    series_keys: Sequence[str],
    x_key: str = "num_steps",
    prefix: str,
    title: str,
    notes: str = "",
) -> dict[str, Path]:
    """Write ``<prefix>.csv``, ``<prefix>.md`` (rows: ``x_key``; columns: one per series, "mean [low, high]":
    :func:`cells_table`; the plot shown below the table) and ``<prefix>.png`` (:func:`plot_cells`).

    Examples:
        >>> import tempfile
        >>> cells = aggregate_seeds([{"v": "a", "num_steps": m, "success_rate": 0.5} for m in (1, 2)], ["v", "num_steps"])
        >>> sorted(write_seed_report(cells, tempfile.mkdtemp(), series_keys=["v"], prefix="t", title="t"))
        ['csv', 'markdown', 'plot']
    """
    if not cells:
        raise ValueError(f"no cells to report in {out_dir}: no finished run has rows yet")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": write_cells_csv(cells, out / f"{prefix}.csv", [*series_keys, x_key]),
             "markdown": out / f"{prefix}.md",
             "plot": plot_cells(cells, out / f"{prefix}.png", series_keys=series_keys, x_key=x_key, title=title)}
    lines = [f"# {title}", ""] + ([notes, ""] if notes else [])
    lines += [f"Mean success [95% interval] by {x_key} (rows) and {', '.join(series_keys)} (columns).", ""]
    lines += cells_table(cells, series_keys=series_keys, x_key=x_key)
    lines += ["", f"![{title}]({prefix}.png)"]
    paths["markdown"].write_text("\n".join(lines) + "\n")
    return paths


def plot_cells(
    cells: Sequence[Mapping[str, Any]],
    path: str | Path,
    *,
    series_keys: Sequence[str],
    x_key: str = "num_steps",
    title: str,
    reference: Mapping[Any, float] | None = None,
    reference_label: str = "reference",
    columns: int = 3,
) -> Path:
    """Plot mean success vs ``x_key`` on a log2 axis with the interval shaded: one panel per value of the last
    series key (``columns`` panels a row), one line per value of the others, one legend under the panels;
    ``reference[panel value]``, where given, is drawn as a dashed horizontal line labelled ``reference_label``
    (e.g. a published figure).

    Examples:
        >>> import tempfile
        >>> cells = aggregate_seeds([{"v": "a", "num_steps": m, "success_rate": 0.5} for m in (1, 2)], ["v", "num_steps"])
        >>> plot_cells(cells, Path(tempfile.mkdtemp()) / "p.png", series_keys=["v"], title="t",
        ...            reference={"a": 0.9}).suffix
        '.png'
    """
    from matplotlib.figure import Figure  # Agg canvas, no pyplot global state

    series, xs, lookup = _grid(cells, series_keys, x_key)
    panel_key = series_keys[-1]  # one panel per value of the last series key (e.g. N), a line per the rest
    panels = list(dict.fromkeys(s[-1] for s in series))
    width, height = min(columns, len(panels)), -(-len(panels) // columns)
    fig = Figure(figsize=(3.4 * width + 1, 3.0 * height + 1.2), layout="constrained")
    grid = fig.subplots(height, width, squeeze=False, sharey=True)
    axes = [ax for row in grid for ax in row]
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    colors = {key: f"C{i % 10}" for i, key in enumerate(dict.fromkeys(s[:-1] for s in series))}  # one per line
    handles = {}
    for ax, panel in zip(axes, panels, strict=False):
        for s in (s for s in series if s[-1] == panel):
            present = [x for x in xs if (s, x) in lookup]
            kept = len(series_keys) - 1 or 1  # the panel names the last key; lines name the others
            line_label = ", ".join(f"{k}={v}" for k, v in zip(series_keys[:kept], s[:kept], strict=True))
            (line,) = ax.plot(present, [lookup[(s, x)]["mean"] for x in present], marker="o", label=line_label,
                              color=colors[s[:-1]])
            handles.setdefault(line_label, line)
            ax.fill_between(present, [lookup[(s, x)]["low"] for x in present],
                            [lookup[(s, x)]["high"] for x in present], color=line.get_color(), alpha=0.12)
        if reference is not None and panel in reference:
            handles.setdefault(reference_label, ax.axhline(reference[panel], color="black", linestyle="--",
                                                           linewidth=1, label=reference_label))
        ax.set_xscale("log", base=2)
        ax.set_xticks(xs, [str(x) for x in xs])
        ax.set_xlabel(x_key)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(True, alpha=0.3)
        ax.set_title(f"{panel_key}={panel}", fontsize=9)
    for row in grid:
        row[0].set_ylabel("success (mean, 95% shaded)", fontsize=8)
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", fontsize=7,
               ncols=min(4, len(handles)))
    fig.suptitle(title, fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path

"""Issue 36's study of adaptive steps per state: tuning on seed 0, judging on seeds 1 and 2, as declared in
``docs/results/adaptive/plan.md`` (written before any run).

A cell is one entry of the sweep's ``num_steps`` at N = 1: a fixed M, or an adaptive rule
(``adaptive:agree:0.05``, ``adaptive:agree:0.05:fine``, ``adaptive:q:0.01``;
:mod:`torchrl_sorl.modules.adaptive`). Its data are a success rate and ``evaluations_per_state_mean`` per seed.
SORL: Espinosa-Dice et al., arXiv 2505.22866.

Examples:
    >>> family("adaptive:agree:0.05:fine"), family("adaptive:q:0.01"), family(4)
    ('agree-fine', 'q', None)
"""

from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sorl_lab.seeds import wilson_interval

__all__ = ["LADDER", "FAMILIES", "Verdict", "best_fixed", "claim_lines", "family", "judge", "pool", "tune"]

#: The trained ladder the rules choose from: the candidates for "the best fixed M" (M = 16 is reported only).
LADDER = (1, 2, 4, 8)
FAMILIES = ("agree", "agree-fine", "q")

#: ``{entry: {seed: (success rate, evaluations per state)}}``
Cells = Mapping[Any, Mapping[int, tuple[float, float]]]


def family(entry: Any) -> str | None:
    """The rule family of a sweep entry, ``None`` for a fixed M."""
    if not isinstance(entry, str) or not entry.startswith("adaptive:"):
        return None
    parts = entry.split(":")
    return "agree-fine" if parts[1] == "agree" and parts[-1] == "fine" else parts[1]


def pool(cells: Cells, seeds: Sequence[int]) -> dict[Any, tuple[float, float]]:
    """``{entry: (success, evaluations)}``: the mean over ``seeds`` (equal episodes per seed: the pooled rate), for
    the entries every one of those seeds has.

    >>> pool({1: {1: (0.5, 1.0), 2: (0.7, 1.0)}, "adaptive:q:0.1": {1: (0.2, 5.0)}}, [1, 2])
    {1: (0.6, 1.0)}
    """
    out = {}
    for entry, by_seed in cells.items():
        if all(s in by_seed for s in seeds):
            out[entry] = (statistics.fmean(by_seed[s][0] for s in seeds), statistics.fmean(by_seed[s][1] for s in seeds))
    return out


def best_fixed(pooled: Mapping[Any, tuple[float, float]], episodes: int) -> tuple[int, float]:
    """The fixed M of :data:`LADDER` with the highest success (ties: the smaller M) and the lower end of its 95%
    Wilson interval over ``episodes`` episodes.

    >>> m, low = best_fixed({1: (0.5, 1), 2: (0.9, 2), 4: (0.9, 4), 8: (0.2, 8)}, 50)
    >>> m, round(low, 3)
    (2, 0.786)
    """
    missing = [m for m in LADDER if m not in pooled]
    if missing:
        raise ValueError(f"the fixed M's {missing} have no result: every M of {LADDER} is needed")
    m = max(LADDER, key=lambda k: (pooled[k][0], -k))
    return m, wilson_interval(pooled[m][0], episodes)[0]


def tune(seed0: Mapping[Any, tuple[float, float]], episodes: int = 50) -> dict[str, Any]:
    """Each family's tolerance from the tuning seed: the cheapest entry whose success reaches L0 (the lower end of
    the best fixed M's interval), else the most successful one (ties: the cheaper).

    >>> tune({1: (0.9, 1), 2: (0.5, 2), 4: (0.5, 4), 8: (0.5, 8), "adaptive:q:0.1": (0.8, 3.0),
    ...       "adaptive:q:0.01": (0.9, 7.0), "adaptive:agree:0.5": (0.1, 3.0)})
    {'agree': 'adaptive:agree:0.5', 'q': 'adaptive:q:0.1'}
    """
    _, low = best_fixed(seed0, episodes)
    chosen = {}
    for name in FAMILIES:
        entries = [e for e in seed0 if family(e) == name]
        if not entries:
            continue
        reaching = [e for e in entries if seed0[e][0] >= low]
        chosen[name] = (min(reaching, key=lambda e: seed0[e][1]) if reaching
                        else max(entries, key=lambda e: (seed0[e][0], -seed0[e][1])))
    return chosen


@dataclass(frozen=True)
class Verdict:
    """One family's judgement in one setting (plan.md, "Judging")."""

    family: str
    entry: str
    success: float
    evaluations: float
    best_m: int
    low: float
    reach_m: int
    reaches: bool
    passes: bool
    reason: str


def judge(pooled: Mapping[Any, tuple[float, float]], tuned: Mapping[str, Any], episodes: int = 100) -> list[Verdict]:
    """Each tuned rule against the judge seeds' pooled cells: it passes when its success reaches L* (the best fixed
    M*'s interval's lower end) at a mean compute below M_reach, the largest fixed M that reaches L*.

    >>> v = judge({1: (0.3, 1), 2: (0.8, 2), 4: (0.85, 4), 8: (0.5, 8), "adaptive:q:0.1": (0.84, 3.5)},
    ...           {"q": "adaptive:q:0.1"})[0]
    >>> v.best_m, v.reach_m, v.passes, v.reason
    (4, 4, True, 'reaches M*=4 at 3.50 < 4 evaluations per state')
    """
    best_m, low = best_fixed(pooled, episodes)
    reach_m = max(m for m in LADDER if pooled[m][0] >= low)
    verdicts = []
    for name, entry in tuned.items():
        if entry not in pooled:
            continue
        success, evaluations = pooled[entry]
        reaches = success >= low
        passes = reaches and evaluations < reach_m
        if passes:
            reason = f"reaches M*={best_m} at {evaluations:.2f} < {reach_m} evaluations per state"
        elif reaches:
            reason = f"reaches M*={best_m}, but at {evaluations:.2f} >= {reach_m} evaluations per state (M_reach)"
        else:
            reason = f"does not reach M*={best_m}: {success:.2f} < L*={low:.3f}"
        if not passes and reach_m == 1:
            reason += "; the one-step policy is best and cheapest"
        verdicts.append(Verdict(name, entry, success, evaluations, best_m, low, reach_m, reaches, passes, reason))
    return verdicts


def read_cells(rows_by_seed: Mapping[int, Sequence[Mapping[str, Any]]]) -> tuple[dict, dict]:
    """``(cells, extra)`` from each seed's ``scaling.csv`` rows at N = 1: :data:`Cells`, and per entry and seed the
    mean steps per state and the latency per call (``{entry: {seed: (steps, ms)}}``)."""
    cells: dict[Any, dict[int, tuple[float, float]]] = {}
    extra: dict[Any, dict[int, tuple[float, float]]] = {}
    for seed, rows in rows_by_seed.items():
        for row in rows:
            if int(row["num_samples"]) != 1:
                continue
            entry = row["num_steps"]
            cells.setdefault(entry, {})[seed] = (float(row["success_rate"]), float(row["evaluations_per_state_mean"]))
            extra.setdefault(entry, {})[seed] = (float(row["steps_per_state_mean"]),
                                                 float(row.get("latency_ms_per_call", "nan")))
    return cells, extra


def _order(entry: Any) -> tuple:
    return (0, entry, "") if family(entry) is None else (1 + FAMILIES.index(family(entry)), float(entry.split(":")[2]), entry)


def setting_section(name: str, cells: Cells, extra: Mapping, tune_seed: int, judge_seeds: Sequence[int],
                    episodes: int) -> tuple[list[str], list[Verdict], dict[str, Any]]:
    """The markdown of one setting (the table of every cell, the tuning and the verdicts), its verdicts and its
    tuned entries."""
    seeds = [tune_seed, *judge_seeds]
    tuned = tune(pool(cells, [tune_seed]), episodes)
    judged = pool(cells, judge_seeds)
    verdicts = judge(judged, tuned, episodes * len(judge_seeds))
    m0, l0 = best_fixed(pool(cells, [tune_seed]), episodes)
    lines = [f"## {name}", "",
             f"Tuning (seed {tune_seed}): M0 = {m0}, L0 = {l0:.3f}; tuned: "
             + ", ".join(f"{f} `{e}`" for f, e in tuned.items()) + ".", ""]
    if verdicts:
        v = verdicts[0]
        lines += [f"Judging (seeds {', '.join(map(str, judge_seeds))} pooled, {episodes * len(judge_seeds)} episodes "
                  f"per cell): M* = {v.best_m}, L* = {v.low:.3f}, M_reach = {v.reach_m}.", "",
                  "| family | tuned entry | pooled success | evaluations per state | verdict |", "|---|---|---|---|---|"]
        lines += [f"| {v.family} | `{v.entry}` | {v.success:.2f} | {v.evaluations:.2f} | "
                  f"{'**yes**' if v.passes else 'no'}: {v.reason} |" for v in verdicts]
        lines.append("")
    lines += ["| entry | pooled success (judge seeds) [95% Wilson] | " + " | ".join(f"seed {s}" for s in seeds)
              + " | steps per state (judge seeds) | evaluations per state (judge seeds) | ms per call (judge seeds) |",
              "|---" * (5 + len(seeds)) + "|"]
    n = episodes * len(judge_seeds)
    for entry in sorted(cells, key=_order):
        by_seed = cells[entry]
        pooled = judged.get(entry)
        text = "n/a" if pooled is None else "{:.2f} [{:.2f}, {:.2f}]".format(pooled[0], *wilson_interval(pooled[0], n))
        per_seed = " | ".join(f"{by_seed[s][0]:.2f}" if s in by_seed else "-" for s in seeds)
        judges = [j for j in judge_seeds if j in by_seed] or list(by_seed)  # the verdict's seeds
        steps = statistics.fmean(extra[entry][j][0] for j in judges)
        evals = statistics.fmean(by_seed[j][1] for j in judges)
        ms = statistics.fmean(extra[entry][j][1] for j in judges)
        mark = " (tuned)" if entry in tuned.values() else ""
        lines.append(f"| `{entry}`{mark} | {text} | {per_seed} | {steps:.2f} | {evals:.2f} | {ms:.2f} |")
    return [*lines, ""], verdicts, tuned


def plot_setting(name: str, cells: Cells, tuned: Mapping[str, Any], judge_seeds: Sequence[int], episodes: int,
                 path: Any) -> None:
    """Success (judge seeds pooled, 95% Wilson bars) against evaluations per state: the fixed M's as a line, each
    family's tolerances as markers, the tuned ones circled."""
    import matplotlib  # noqa: PLC0415  (a plotting backend only where a page is written)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    judged = pool(cells, judge_seeds)
    n = episodes * len(judge_seeds)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))

    def bars(entries: list) -> tuple[list, list, list]:
        xs = [judged[e][1] for e in entries]
        ys = [judged[e][0] for e in entries]
        intervals = [wilson_interval(y, n) for y in ys]
        return xs, ys, [[max(y - lo, 0.0) for y, (lo, _) in zip(ys, intervals, strict=True)],  # (rounding at 1)
                        [max(hi - y, 0.0) for y, (_, hi) in zip(ys, intervals, strict=True)]]

    fixed = sorted(e for e in judged if family(e) is None)
    xs, ys, err = bars(fixed)
    ax.errorbar(xs, ys, yerr=err, fmt="-o", color="black", capsize=3, label="fixed M")
    for m, x, y in zip(fixed, xs, ys, strict=True):
        ax.annotate(f"M={m}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    for marker, fam in zip("s^v", FAMILIES, strict=True):
        entries = sorted((e for e in judged if family(e) == fam), key=_order)
        if entries:
            xs, ys, err = bars(entries)
            ax.errorbar(xs, ys, yerr=err, fmt=marker, alpha=0.7, capsize=2, label=fam)
            if tuned.get(fam) in judged:
                ax.plot(*reversed(judged[tuned[fam]]), "o", ms=14, mfc="none", mec="red")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("network evaluations per state (mean)")
    ax.set_ylabel(f"success (seeds {', '.join(map(str, judge_seeds))} pooled, N = 1)")
    ax.set_title(f"{name}: adaptive steps against fixed M (tuned: red circle)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def claim_lines(verdicts: Mapping[str, Sequence[Verdict] | None]) -> list[str]:
    """The plan's claim per family: yes in every setting (``None``: a setting not judged yet, so no verdict).

    >>> v = Verdict("q", "adaptive:q:0.1", 1.0, 3.0, 2, 0.9, 4, True, True, "reaches")
    >>> claim_lines({"a": [v], "b": None})[-1]
    '- **q**: a yes; b not judged yet: **not settled** (needs every setting)'
    """
    lines = ["## The claim, per rule family", "",
             "It holds for a family when its tuned rule passes in all three settings (plan.md). Three families are "
             "judged without a multiple-comparison correction.", ""]
    for name in FAMILIES:
        parts, settled, holds = [], True, True
        for setting, found in verdicts.items():
            if found is None:
                parts.append(f"{setting} not judged yet")
                settled = False
                continue
            mine = [v for v in found if v.family == name]
            passed = bool(mine) and mine[0].passes
            holds &= passed
            parts.append(f"{setting} {'yes' if passed else 'no'}")
        verdict = ("**does not hold**" if not holds else "**holds**") if settled or not holds else "**not settled** (needs every setting)"
        lines.append(f"- **{name}**: {'; '.join(parts)}: {verdict}")
    return lines

"""The verifier study's bar (docs/results/verifier/plan.md) by hand: harmed cells, the held-out judgement and its
noise floor, on made-up rows whose outcome is known."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from sorl_lab.seeds import chance_of_harm, harm_counts

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples" / "sorl"))
import study  # noqa: E402


def rows(seed: int, rule: str, ones: dict[int, float], scaled: dict[tuple[int, int], float]) -> list[dict]:
    """One run's rows as ``study.verifier`` gathers them, 50 episodes a cell: the N = 1 cells (evaluated once, with
    argmax) under argmax and again under ``rule``, and ``rule``'s N > 1 cells."""
    cell = {"code": "ours", "seed": seed, "num_episodes": 50}
    return ([{**cell, "rule": name, "num_steps": m, "num_samples": 1, "success_rate": s}
             for name in dict.fromkeys(["argmax", rule]) for m, s in ones.items()]
            + [{**cell, "rule": rule, "num_steps": m, "num_samples": n, "success_rate": s}
               for (m, n), s in scaled.items()])


def test_a_harmed_cell_is_below_the_wilson_interval_of_n1_at_the_same_m():
    # N = 1 at 0.9 over 50 episodes: the interval's lower end is 0.786; 0.78 is harmed, 0.80 is not
    run = rows(0, "argmax", {1: 0.9, 2: 0.5}, {(1, 4): 0.78, (1, 8): 0.80, (2, 4): 0.4, (2, 8): 0.3})
    harmed, mean = study._harm(run)
    assert harmed == 2  # M = 1 N = 4 (0.78 < 0.786) and M = 2 N = 8 (0.3 < 0.366); 0.4 at M = 2 is within
    assert mean == pytest.approx((0.78 + 0.80 + 0.4 + 0.3) / 4)


def test_the_judgement_needs_no_harmed_cell_and_a_gain_where_n1_is_below_0_9():
    ones = {1: 0.96, 2: 0.6}
    good = [*rows(5, "margin:0.2", ones, {(1, 4): 0.96, (2, 4): 0.7}),
            *rows(6, "margin:0.2", ones, {(1, 4): 0.94, (2, 4): 0.62})]
    harmed, weak, ok = study._judge(good, "margin:0.2")
    assert harmed == [0, 0] and weak == ["M=2 N=4: 0.66 vs 0.60"] and ok
    flat = [r if r["num_samples"] == 1 else {**r, "success_rate": 0.6 if r["num_steps"] == 2 else r["success_rate"]}
            for r in good]
    assert study._judge(flat, "margin:0.2")[2] is False  # (b): equal to N = 1 is not above it
    hurt = [r if (r["seed"], r["num_steps"], r["num_samples"]) != (6, 1, 4) else {**r, "success_rate": 0.5}
            for r in good]
    harmed, _, ok = study._judge(hurt, "margin:0.2")
    assert harmed == [0, 1] and not ok  # (a): one harmed cell in one run fails the rule


def test_the_noise_floor_convolves_each_run_and_m_s_harm_counts():
    run = [*rows(5, "argmax", {1: 0.9, 2: 0.5}, {}), *rows(6, "argmax", {1: 1.0}, {})]
    floor = study._noise_floor(run, cells=3)
    parts = [harm_counts(p, 50, 3) for p in (0.9, 0.5, 1.0)]
    assert parts[2] == [1.0, 0.0, 0.0, 0.0]  # at N = 1 = 1.0 no cell can fall below the interval by chance
    assert len(floor) == 10 and sum(floor) == pytest.approx(1.0)
    assert floor[0] == pytest.approx(parts[0][0] * parts[1][0])
    assert floor[1] == pytest.approx(parts[0][0] * parts[1][1] + parts[0][1] * parts[1][0])
    expected = sum(chance_of_harm(p, 50, 3)[0] for p in (0.9, 0.5))
    assert sum(k * p for k, p in enumerate(floor)) == pytest.approx(expected)

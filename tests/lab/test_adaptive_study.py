"""Issue 36's adaptive study: the plan's tuning and judging rules by hand, and the page from scaling.csv files."""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib.image
import pytest

from sorl_lab.adaptive_study import best_fixed, judge, pool, tune
from sorl_lab.seeds import wilson_interval
from torchrl_sorl.scaling import write_scaling_report

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples" / "sorl"))
import study  # noqa: E402


def test_best_fixed_ties_go_to_the_smaller_m_and_m16_is_no_candidate():
    m, low = best_fixed({1: (0.6, 1), 2: (0.8, 2), 4: (0.8, 4), 8: (0.1, 8), 16: (1.0, 16)}, 50)
    assert m == 2 and low == pytest.approx(wilson_interval(0.8, 50)[0])
    with pytest.raises(ValueError, match=r"\[8\] have no result"):
        best_fixed({1: (0.6, 1), 2: (0.8, 2), 4: (0.8, 4)}, 50)


def test_tuning_takes_the_cheapest_reaching_tolerance_else_the_most_successful():
    # M0 = 4 at 0.9 over 50 episodes: L0 = 0.786
    seed0 = {1: (0.2, 1), 2: (0.5, 2), 4: (0.9, 4), 8: (0.85, 8),
             "adaptive:agree:0.01": (0.9, 14.0), "adaptive:agree:0.1": (0.8, 6.0), "adaptive:agree:0.5": (0.3, 3.0),
             "adaptive:agree:0.1:fine": (0.7, 6.0), "adaptive:agree:0.5:fine": (0.7, 3.0),
             "adaptive:q:0.01": (0.6, 9.0)}
    assert tune(seed0) == {"agree": "adaptive:agree:0.1",  # 0.8 >= 0.786 at 6 < 14
                           "agree-fine": "adaptive:agree:0.5:fine",  # none reaches; tie at 0.7: the cheaper
                           "q": "adaptive:q:0.01"}


def test_judging_names_each_outcome():
    # pooled over 100 episodes: M* = 4 at 0.8, L* = wilson(0.8, 100) low = 0.711; M = 8 (0.75) reaches too
    pooled = {1: (0.1, 1), 2: (0.6, 2), 4: (0.8, 4), 8: (0.75, 8),
              "adaptive:agree:0.1": (0.78, 6.0), "adaptive:agree:0.01": (0.8, 9.0), "adaptive:q:0.1": (0.5, 3.0)}
    low = wilson_interval(0.8, 100)[0]
    by = {v.family: v for v in judge(pooled, {"agree": "adaptive:agree:0.1", "agree-fine": "adaptive:agree:0.01",
                                              "q": "adaptive:q:0.1"})}
    assert {v.best_m for v in by.values()} == {4} and {v.reach_m for v in by.values()} == {8}
    assert by["agree"].passes and by["agree"].low == pytest.approx(low)
    assert not by["agree-fine"].passes and by["agree-fine"].reaches and ">= 8" in by["agree-fine"].reason
    assert not by["q"].reaches and "does not reach" in by["q"].reason


def test_one_step_best_means_no_rule_can_pass():
    pooled = {1: (1.0, 1), 2: (0.5, 2), 4: (0.4, 4), 8: (0.1, 8), "adaptive:agree:0.5": (1.0, 3.0)}
    (v,) = judge(pooled, {"agree": "adaptive:agree:0.5"})
    assert v.reaches and not v.passes and v.reach_m == 1 and "one-step policy is best and cheapest" in v.reason


def test_pool_keeps_entries_every_seed_has():
    assert pool({1: {1: (0.4, 1.0), 2: (0.6, 1.0)}, 2: {1: (1.0, 2.0)}}, [1, 2]) == {1: (0.5, 1.0)}


def test_report_only_writes_the_page_and_plots_from_scaling_csvs(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    for seed in (0, 1, 2):
        rows = [{"num_steps": m, "num_samples": 1, "success_rate": s, "steps_per_state_mean": m,
                 "evaluations_per_state_mean": m, "latency_ms_per_call": 0.1 * m, "latency_ms_per_state": 0.01 * m}
                for m, s in ((1, 0.2), (2, 0.6), (4, 0.9), (8, 0.9), (16, 0.7))]
        rows += [{"num_steps": f"adaptive:agree:{t}", "num_samples": 1, "success_rate": s,
                  "steps_per_state_mean": 3.0, "evaluations_per_state_mean": e, "latency_ms_per_call": 3.1,
                  "latency_ms_per_state": 0.3}
                 for t, s, e in (("0.05", 0.9, 7.0), ("0.5", 0.5, 3.0))]
        write_scaling_report(rows, runs / "default" / f"seed{seed}" / "eval")
    study.main(["adaptive", "--runs", str(runs), "--out", str(out), "--settings", "default", "demo", "--report-only"])
    page = (out / "adaptive.md").read_text()
    assert "M* = 4" in page and "M_reach = 8" in page  # 0.9 at M = 4 and 8: ties go to the smaller M
    assert "| agree | `adaptive:agree:0.05` | 0.90 | 7.00 | **yes**: reaches M*=4 at 7.00 < 8" in page
    assert "## demo" in page and "Not evaluated yet: seeds [0, 1, 2]" in page
    assert "- **agree**: default yes; demo not judged yet: **not settled**" in page
    assert matplotlib.image.imread(out / "default.png").shape[-1] in (3, 4)
    assert (out / "runs" / "default" / "seed2" / "scaling.csv").is_file()  # the per-run reports beside the page

from __future__ import annotations

import csv

import matplotlib.image
import pytest
from torchrl.envs.utils import RandomPolicy

from tests.policies import CubeOraclePolicy
from torchrl_sorl.envs import make_ogbench_env
from torchrl_sorl.scaling import run_scaling_sweep, write_scaling_report


def _rows() -> list[dict]:
    rows = []
    for n in (1, 4):
        for m in (1, 2, 4, 8):
            rows.append(
                {
                    "num_steps": m,
                    "num_samples": n,
                    "success_rate": round(0.05 * m + 0.1 * (n > 1), 4),
                    "return_mean": -100.0 + m,
                    "latency_ms_per_state": 0.25 * m * n,
                    "num_episodes": 10,
                }
            )
    return rows


def test_report_files_hold_the_values(tmp_path):
    rows = _rows()
    paths = write_scaling_report(rows, tmp_path / "report", title="cube-single task2")
    for path in paths.values():
        assert path.exists() and path.stat().st_size > 0
    with paths["csv"].open() as file:
        read = list(csv.DictReader(file))
    assert [float(r["success_rate"]) for r in read] == [r["success_rate"] for r in rows]
    assert [int(r["num_steps"]) for r in read] == [r["num_steps"] for r in rows]
    assert [float(r["latency_ms_per_state"]) for r in read] == [
        r["latency_ms_per_state"] for r in rows
    ]
    markdown = paths["markdown"].read_text()
    assert markdown.startswith("# cube-single task2")
    assert "| M | num_samples=1 | num_samples=4 |" in markdown
    assert "| 8 | 0.4 | 0.5 |" in markdown  # pivot: M=8 at N=1 and N=4
    assert (
        "| num_steps | num_samples | success_rate | return_mean | latency_ms_per_state | num_episodes |"
        in markdown
    )
    assert "| 4 | 4 | 0.3 | -96 | 4 | 10 |" in markdown
    for key in ("steps_plot", "latency_plot"):
        image = matplotlib.image.imread(paths[key])
        assert image.shape[0] > 100 and image.shape[1] > 100
        assert image.std() > 0


def test_seeds_are_averaged_and_series_keys_split_lines(tmp_path):
    rows = [
        {"max_k_backprop": k, "num_steps": m, "num_samples": 1, "seed": s,
         "success_rate": 0.1 * s + 0.5 * (k == 2), "latency_ms_per_state": 1.0}
        for k in (1, 2) for m in (1, 16) for s in (0, 1)
    ]  # fmt: skip
    paths = write_scaling_report(rows, tmp_path, series_keys=("max_k_backprop", "num_samples"))
    markdown = paths["markdown"].read_text()
    assert "| M | max_k_backprop=1, num_samples=1 | max_k_backprop=2, num_samples=1 |" in markdown
    assert "| 16 | 0.05 | 0.55 |" in markdown


def test_bad_rows_are_refused(tmp_path):
    with pytest.raises(ValueError, match="no sweep rows"):
        write_scaling_report([], tmp_path)
    with pytest.raises(KeyError, match="latency_ms_per_state"):
        write_scaling_report([{"num_steps": 1, "num_samples": 1, "success_rate": 0.5}], tmp_path)
    row = {
        "num_steps": 1,
        "num_samples": 1,
        "success_rate": float("nan"),
        "latency_ms_per_state": 1.0,
    }
    with pytest.raises(ValueError, match="non-finite"):
        write_scaling_report([row], tmp_path)


def test_sweep_on_real_env(tmp_path):
    env = make_ogbench_env("cube-single-play-singletask-task2-v0", seed=0)
    oracle = CubeOraclePolicy(env)
    random_policy = RandomPolicy(env.action_spec)
    calls = []

    def make_policy(steps: int, samples: int):
        calls.append((steps, samples))
        return oracle if samples > 1 else random_policy

    rows = run_scaling_sweep(
        make_policy,
        env,
        num_steps=(1, 2),
        num_samples=(1, 4),
        num_episodes=1,
        extra={"max_k_backprop": 2},
    )
    assert calls == [(1, 1), (2, 1), (1, 4), (2, 4)]
    assert [r["success_rate"] for r in rows] == [0.0, 0.0, 1.0, 1.0]
    assert all(r["max_k_backprop"] == 2 and r["num_episodes"] == 1 for r in rows)
    paths = write_scaling_report(rows, tmp_path)
    assert "| 2 | 0 | 1 |" in paths["markdown"].read_text()
    env.close()


def test_adaptive_rules_sweep_beside_fixed_m_with_their_compute_columns(tmp_path):
    """``scaling_sweep`` (the trainer's and the evaluator's) with adaptive entries: they run at N = 1 only, every row
    has the mean steps and network evaluations per state, and the report plots success against evaluations."""
    import torch
    from torchrl.data import Bounded

    from torchrl_sorl.methods import SORL
    from torchrl_sorl.trainer.loop import scaling_sweep

    env = make_ogbench_env("cube-single-play-singletask-task2-v0", seed=0)
    torch.manual_seed(0)
    net = {"actor_hidden": [8], "critic_hidden": [8], "actor_layer_norm": False, "critic_layer_norm": True}
    spec = env.action_spec_unbatched
    loss = SORL.build_loss(env.observation_spec_unbatched["observation"].shape[-1],
                           Bounded(spec.space.low, spec.space.high, shape=spec.shape), net,
                           {"discount": 0.99, "max_k_backprop": 2, "num_qvalue_nets": 2})
    sweep = {"num_steps": [1, 2, "adaptive:agree:0.05", "adaptive:q:inf"], "num_samples": [1, 2], "num_episodes": 1,
             "verifier": "argmax"}
    rows, report = scaling_sweep(loss, env, sweep, 0, tmp_path, "cube-single task2")
    env.close()
    cells = {(r["num_steps"], r["num_samples"]): r for r in rows}
    assert list(cells) == [(1, 1), (2, 1), ("adaptive:agree:0.05", 1), ("adaptive:q:inf", 1), (1, 2), (2, 2)]
    assert [(cells[(m, n)]["steps_per_state_mean"], cells[(m, n)]["evaluations_per_state_mean"])
            for m, n in [(1, 1), (2, 1), (1, 2), (2, 2)]] == [(1, 1), (2, 2), (1, 2 + 4), (2, 4 + 4)]
    assert 1 <= cells[("adaptive:agree:0.05", 1)]["steps_per_state_mean"] <= 2
    assert cells[("adaptive:agree:0.05", 1)]["evaluations_per_state_mean"] == 3  # the ladder 1, 2: both levels
    q = cells[("adaptive:q:inf", 1)]
    assert (q["steps_per_state_mean"], q["evaluations_per_state_mean"]) == (1, 3 + 2 * 2)
    assert all(r["latency_ms_per_call"] > 0 for r in rows)
    assert loss.actor_network.num_steps == 2  # the training step count is restored
    assert report["evaluations_plot"].is_file()
    markdown = report["markdown"].read_text()
    assert "| adaptive:agree:0.05 |" in markdown and "evaluations_per_state_mean" in markdown


def test_choose_cell_picks_the_best_cell_within_the_budget(tmp_path):
    from torchrl_sorl.scaling import Cell, choose_cell, read_scaling_rows

    rows = [{"num_steps": m, "num_samples": n, "success_rate": s, "latency_ms_per_state": 0.1 * t,
             "latency_ms_per_call": t}
            for m, n, s, t in [(1, 1, 0.2, 0.5), (2, 1, 0.6, 1.0), (4, 1, 0.6, 2.0), (8, 1, 0.9, 4.0),
                               (2, 4, 0.8, 3.0), ("adaptive:agree:0.05", 1, 0.85, 2.5)]]
    assert choose_cell(rows, 10.0) == Cell(8, 1, 0.9, 4.0)
    assert choose_cell(rows, 2.5) == Cell("adaptive:agree:0.05", 1, 0.85, 2.5)
    assert choose_cell(rows, 2.5, fixed_only=True) == Cell(2, 1, 0.6, 1.0)  # ties in success: the faster cell
    assert choose_cell(rows, 3.0, fixed_only=True) == Cell(2, 4, 0.8, 3.0)
    assert choose_cell(rows, 0.05, latency_key="latency_ms_per_state").num_steps == 1
    with pytest.raises(ValueError, match=r"budget_ms=0.4 is below every cell's latency_ms_per_call: the fastest is "
                                         r"M=1, N=1 at 0.5 ms"):
        choose_cell(rows, 0.4)
    seeds = [{**rows[0], "success_rate": 0.4, "latency_ms_per_call": 0.7}, *rows]  # a cell's rows are averaged
    assert choose_cell(seeds, 0.6) == Cell(1, 1, pytest.approx(0.3), pytest.approx(0.6))
    with pytest.raises(KeyError, match="latency_key='latency_ms_per_state'"):
        choose_cell([{k: v for k, v in rows[0].items() if k != "latency_ms_per_call"}], 1.0)
    path = write_scaling_report(rows, tmp_path)["csv"]  # the same choice from the report's CSV
    assert choose_cell(read_scaling_rows(path), 2.5) == Cell("adaptive:agree:0.05", 1, 0.85, 2.5)

"""``examples/sorl/compare_dataset.py``: one OGBench file's statistics (``info``) and two side by side (``compare``),
on a tiny generated dataset, and the refusal of a file whose widths are another task's."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

pytest.importorskip("ogbench")

import compare_dataset  # noqa: E402  (examples/sorl/compare_dataset.py, on pytest's pythonpath)

from torchrl_sorl.data import generate_ogbench_dataset  # noqa: E402

MAZE = "pointmaze-medium-navigate-singletask-task1-v0"  # the trainer's single-task name
MAZE_ENV = "pointmaze-medium-singletask-task1-v0"


@pytest.fixture(scope="module")
def maze_npz(tmp_path_factory):
    """2 train + 1 val pointmaze-medium navigate episodes of 30 steps."""
    out = tmp_path_factory.mktemp("ogbench") / "pointmaze-medium-navigate-v0.npz"
    generate_ogbench_dataset("pointmaze-medium-navigate-v0", out, num_episodes=2, num_val_episodes=1,
                             max_episode_steps=30, seed=0, progress=False)  # fmt: skip
    return out


def test_info_and_compare(maze_npz, capsys):
    assert compare_dataset.main(["info", str(maze_npz), "--task", MAZE_ENV]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["num_episodes"] == 2 and stats["episode_length_mean"] == 30
    assert len(stats["action_mean"]) == 2 and 0.0 <= stats["success_rate_episodes"] <= 1.0
    assert compare_dataset.main(["compare", str(maze_npz), str(maze_npz)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0] == "| statistic | reference | candidate |" and "| action_std[1] |" in table[-1]


def test_info_takes_the_trainer_s_single_task_name(maze_npz, capsys):
    assert compare_dataset.main(["info", str(maze_npz), "--task", MAZE]) == 0  # a gymnasium traceback before
    by_name = json.loads(capsys.readouterr().out)
    assert compare_dataset.main(["info", str(maze_npz), "--task", MAZE_ENV]) == 0
    by_env = json.loads(capsys.readouterr().out)
    assert by_name["success_rate_states"] == by_env["success_rate_states"] and by_name["task"] == MAZE


def test_a_file_of_another_task_is_refused(tmp_path, capsys):
    """Observation width 4 for pointmaze (2): info and compare refuse it with both widths, before relabelling."""
    rng = np.random.default_rng(0)
    terminals = np.zeros(10, bool)
    terminals[[4, 9]] = True
    path = tmp_path / "pointmaze-medium-navigate-v0.npz"
    np.savez(path, observations=rng.normal(size=(10, 4)).astype(np.float32), terminals=terminals,
             actions=rng.uniform(-1, 1, size=(10, 2)).astype(np.float32), qpos=np.zeros((10, 2), np.float32))
    match = (r"pointmaze-medium-navigate-v0.npz: key 'observations' has width 4, but the environment "
             r"'pointmaze-medium-singletask-task1-v0' has width 2: the file belongs to another task")
    for argv in (["info", str(path), "--task", MAZE], ["compare", str(path), str(path), "--task", MAZE]):
        assert compare_dataset.main(argv) == 2, argv
        assert re.search(match, capsys.readouterr().err), argv
    assert compare_dataset.main(["info", str(tmp_path / "none.npz")]) == 2  # a missing file: one line, no traceback
    assert capsys.readouterr().err.startswith("error: ")


@pytest.mark.parametrize(("name", "match"), [("missing.npz", r"OGBench dataset file not found: .*missing.npz"),
                                             ("terminals.npz", r"terminals.npz: key 'terminals' has shape \(10, 2\)")])
def test_a_bad_file_is_one_line_and_exit_2(name, match, tmp_path, capsys):
    term = np.zeros((10, 2), bool)
    term[-1] = True
    np.savez(tmp_path / "terminals.npz", observations=np.zeros((10, 4), np.float32),
             actions=np.zeros((10, 2), np.float32), terminals=term)
    assert compare_dataset.main(["info", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and re.search(match, err), err

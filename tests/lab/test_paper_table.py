"""The sweep report on hand-made sweep directories: statuses, task means per seed, intervals, published numbers."""

from __future__ import annotations

import csv
import statistics
import sys
from pathlib import Path

import pytest
import yaml
from torchrl.checkpoint import Checkpoint, CheckpointRotation

from sorl_lab.paper_table import write_sweep_report
from sorl_lab.published import published_success
from sorl_lab.seeds import t_interval
from sorl_lab.sweep_runs import expected_jobs, find_runs

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples" / "sorl"))
import aggregate  # noqa: E402

ENV = "cube-single-play"
SUCCESS = {  # (task, seed) -> success at (N, M) = (1, 1), (1, 2), (4, 1), (4, 2)
    (1, 0): (0.2, 0.4, 0.6, 0.8), (2, 0): (0.4, 0.6, 0.8, 1.0),
    (1, 1): (0.0, 0.2, 0.2, 0.4), (2, 1): (0.2, 0.2, 0.4, 0.4),
    (1, 2): (1.0, 1.0, 1.0, 1.0),  # seed 2 has no finished task 2: left out of the environment's mean
}
GRID = [(1, 1), (1, 2), (4, 1), (4, 2)]


def _job(sweep: Path, task: int, seed: int) -> Path:
    job = sweep / f"{ENV}-singletask-task{task}-v0" / f"seed{seed}"
    (job / ".hydra").mkdir(parents=True)
    config = {"seed": seed, "task_id": task, "task": {"name": f"{ENV}-singletask-task${{task_id}}-v0"},
              "output_dir": "${hydra:runtime.output_dir}"}  # unresolvable outside Hydra, as in a real job
    (job / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    overrides = ["+sweep=paper", f"ogbench={ENV}", f"task_id={task}", f"seed={seed}"]
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    return job


def _finished(sweep: Path, task: int, seed: int) -> None:
    scaling = _job(sweep, task, seed) / "scaling"
    scaling.mkdir()
    with (scaling / "scaling.csv").open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["num_steps", "num_samples", "success_rate", "return_mean"])
        for (samples, steps), value in zip(GRID, SUCCESS[(task, seed)], strict=True):
            writer.writerow([steps, samples, value, -1.0])


def _checkpoint(directory: Path, step: int) -> None:
    """A checkpoint of ``step`` updates, as SORLTrainer's rotation names and describes it."""
    CheckpointRotation(directory, keep_last=1).save(Checkpoint(run={"step": step}), step=step,
                                                   metadata={"optim_steps": step})


@pytest.fixture
def sweep(tmp_path) -> Path:
    root = tmp_path / "sweep"
    for task, seed in SUCCESS:
        _finished(root, task, seed)
    _checkpoint(_job(root, 2, 2) / "checkpoints", 500)
    _job(root, 1, 3)  # started, then failed: no checkpoint, no report
    multirun = {"hydra": {"sweeper": {"_target_": "hydra._internal.core_plugins.basic_sweeper.BasicSweeper",
                                      "params": {"ogbench": ENV, "task_id": "1,2", "seed": "range(4)"}},
                          "overrides": {"task": ["+sweep=paper"]}}}
    (root / "multirun.yaml").write_text(yaml.safe_dump(multirun, sort_keys=False))  # asks for task 2 seed 3, never started
    return root


def test_runs_are_classified_and_the_never_started_job_is_found(sweep):
    runs = {(r.task_id, r.seed): r for r in find_runs(sweep)}
    assert {key: r.status for key, r in runs.items() if r.status != "finished"} == {
        (2, 2): "unfinished", (1, 3): "failed", (2, 3): "missing"}
    assert runs[(2, 2)].step == 500 and runs[(2, 3)].directory is None
    assert {r.environment for r in runs.values()} == {ENV}
    assert len(expected_jobs(sweep / "multirun.yaml")) == 8


def test_a_finished_job_relaunched_for_more_updates_is_unfinished_until_it_ends(tmp_path):
    _finished(tmp_path, 1, 0)
    job = tmp_path / f"{ENV}-singletask-task1-v0" / "seed0"
    _checkpoint(job / "checkpoints", 100)
    config = job / ".hydra" / "config.yaml"
    config.write_text(config.read_text() + "optim: {gradient_steps: 100}\n")
    assert [(r.status, r.step) for r in find_runs(tmp_path)] == [("finished", 100)]
    config.write_text(config.read_text().replace("gradient_steps: 100", "gradient_steps: 200"))
    assert [(r.status, r.step) for r in find_runs(tmp_path)] == [("unfinished", 100)]


def test_environment_mean_over_tasks_then_seeds_beside_the_paper(sweep, tmp_path):
    paths = write_sweep_report(sweep, tmp_path / "report")
    with paths["environments_csv"].open(newline="") as file:
        cells = {(int(c["num_samples"]), int(c["num_steps"])): c for c in csv.DictReader(file)}
    for i, grid in enumerate(GRID):
        per_seed = [statistics.fmean(SUCCESS[(task, seed)][i] for task in (1, 2)) for seed in (0, 1)]
        mean, half = t_interval(per_seed)
        cell = cells[grid]
        assert int(cell["n"]) == 2 and [float(v) for v in cell["values"].split()] == pytest.approx(per_seed)
        assert (float(cell["mean"]), float(cell["low"]), float(cell["high"])) == pytest.approx(
            (mean, max(mean - half, 0.0), min(mean + half, 1.0)))
        assert float(cell["paper_sorl"]) == published_success(ENV) == 0.97
    with paths["tasks_csv"].open(newline="") as file:
        task1 = [c for c in csv.DictReader(file) if c["task_id"] == "1" and c["num_samples"] == "1"]
    assert [int(c["n"]) for c in task1] == [3, 3]  # per task, every finished seed counts (seed 2 too)

    table = paths["table"].read_text()
    # N = 1, M = 1: seed means 0.3 and 0.1 -> 20 [0, 147] clipped to [0, 100]; paper SORL 97, FQL 96
    assert "| cube-single-play | 2 | 2 | 20 [0, 100] | 35 [0, 100] | 97 | 96 |" in table
    assert "## best-of-4" in table
    assert "cube-single-play seed 2: tasks 2 not finished" in table
    assert "5 finished, 1 unfinished, 1 failed, 1 missing." in table
    assert f"- unfinished: `ogbench={ENV} task_id=2 seed=2`: latest checkpoint at step 500" in table
    assert f"- missing: `ogbench={ENV} task_id=2 seed=3`: never started" in table
    assert paths["plot"].stat().st_size > 0


def test_cli_prints_the_table_and_refuses_an_empty_directory(sweep, tmp_path, capsys):
    aggregate.main([str(sweep)])
    assert "## plain sampling (N = 1)" in capsys.readouterr().out
    assert (sweep / "report" / "table.md").is_file()
    with pytest.raises(SystemExit) as exit_info:
        aggregate.main([str(tmp_path / "empty")])
    assert exit_info.value.code == 2
    assert "no runs" in capsys.readouterr().err


def test_published_numbers_are_the_papers():
    from sorl_lab.published import PUBLISHED_SUCCESS

    assert len(PUBLISHED_SUCCESS) == 8
    assert PUBLISHED_SUCCESS["antmaze-large-navigate"] == {"BC": 11, "IQL": 53, "ReBRAC": 81, "IDQL": 21,
                                                           "FQL": 79, "SORL": 89}
    assert PUBLISHED_SUCCESS["cube-double-play"]["SORL"] == 25


def test_runs_that_differ_beside_task_and_seed_are_refused_in_one_table_and_reported_one_setting_at_a_time(
        sweep, tmp_path, capsys):
    """A key swept beside the grid (here loss=sorl,fql in its own folder level): one table would average the two
    settings as seeds, so it is refused, naming the key; --where reports one setting."""
    for loss, value in (("sorl", 0.9), ("fql", 0.1)):
        job = tmp_path / "mixed" / f"{ENV}-singletask-task1-v0" / loss / "seed0"
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"seed": 0, "task_id": 1,
                                                                    "task": {"name": f"{ENV}-singletask-task1-v0"}}))
        (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"ogbench={ENV}", "task_id=1", "seed=0",
                                                                       f"loss={loss}"]))
        (job / "scaling").mkdir()
        (job / "scaling" / "scaling.csv").write_text(f"num_steps,num_samples,success_rate\n1,1,{value}\n")
    with pytest.raises(ValueError, match=r"differ in loss besides task and seed.*--where loss=fql"):
        write_sweep_report(tmp_path / "mixed")
    aggregate.main([str(tmp_path / "mixed"), "--where", "loss=sorl", "--out", str(tmp_path / "sorl")])
    assert "| 90 |" in (tmp_path / "sorl" / "table.md").read_text()
    with pytest.raises(SystemExit) as exit_info:
        aggregate.main([str(tmp_path / "mixed")])
    assert exit_info.value.code == 2 and "besides task and seed" in capsys.readouterr().err

"""The paper sweep config end to end at tiny scale, through Hydra's joblib launcher: 2 pointmaze tasks x 2 seeds
in 2 processes, one job killed (SIGKILL) after its first checkpoint and resumed by the sweep, two jobs with a bad
seed that fail alone, then the table."""

from __future__ import annotations

import csv
import datetime
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sorl_lab.paper_table import write_sweep_report
from sorl_lab.seeds import t_interval
from tests.trainer.configs import ROOT, SCRIPT_ENV, tiny_overrides
from torchrl_sorl.checkpoint import read_checkpoint, saved_steps

pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="needs hydra-joblib-launcher (.[sweep-local])")

STEPS = 300
ENV = {**SCRIPT_ENV, "OMP_NUM_THREADS": "1"}
TASK = "pointmaze-medium-navigate-singletask-task{}-v0"


def _train(sweep_dir: Path, data_dir: Path, *overrides: str) -> list[str]:
    tiny = [o for o in tiny_overrides(data_dir, None, steps=STEPS) if not o.startswith("checkpoint.interval=")]
    return [sys.executable, str(ROOT / "examples/sorl/train.py"), "-m", "+sweep=paper",
            "ogbench=pointmaze-medium-navigate", f"hydra.sweep.dir={sweep_dir}", *tiny, "checkpoint.interval=50",
            *overrides]


def _kill_after_first_checkpoint(command: list[str], ckpt_dir: Path, log: Path) -> int:
    """Run ``command`` (one job, Hydra's in-process launcher), SIGKILL it once a checkpoint exists; its step."""
    with log.open("w") as output:
        job = subprocess.Popen(command, cwd=ROOT, env=ENV, stdout=output, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while not saved_steps(ckpt_dir):
        assert job.poll() is None, f"the job ended before its first checkpoint: {log.read_text()[-3000:]}"
        assert time.monotonic() < deadline, "no checkpoint within 120 s"
        time.sleep(0.01)
    job.send_signal(signal.SIGKILL)
    assert job.wait(timeout=60) == -signal.SIGKILL
    assert not (ckpt_dir.parent / "scaling" / "scaling.csv").exists(), "the job finished before it was killed"
    return max(saved_steps(ckpt_dir))


def _log_span(log: Path) -> tuple[datetime.datetime, datetime.datetime]:
    stamps = [datetime.datetime.fromisoformat(line[1:24].replace(",", "."))
              for line in log.read_text().splitlines() if line.startswith("[20")]
    return stamps[0], stamps[-1]


def _success(path: Path) -> dict[tuple[int, int], float]:
    with path.open(newline="") as file:
        return {(int(r["num_samples"]), int(r["num_steps"])): float(r["success_rate"]) for r in csv.DictReader(file)}


@pytest.mark.slow  # 56 s: a real parallel sweep with a kill; the suite's 10-minute budget
def test_joblib_sweep_runs_in_parallel_resumes_a_killed_job_and_aggregates(tmp_path):
    sweep_dir, data_dir = tmp_path / "sweep", tmp_path / "data"
    killed = sweep_dir / TASK.format(1) / "seed0"
    step = _kill_after_first_checkpoint(_train(sweep_dir, data_dir, "task_id=1", "seed=0"), killed / "checkpoints",
                                        tmp_path / "killed.log")
    assert 0 < step < STEPS

    partial = write_sweep_report(sweep_dir)["table"].read_text()
    assert f"latest checkpoint at step {step}" in partial and "1 unfinished." in partial

    sweep = subprocess.run(
        _train(sweep_dir, data_dir, "task_id=1,2", "seed=0,1,-1", "hydra/launcher=local", "hydra.launcher.n_jobs=2"),
        cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=600,
    )
    assert sweep.returncode == 1 and "seed=-1: allowed: an integer >= 0" in sweep.stderr, sweep.stderr[-3000:]
    jobs = {(task, seed): sweep_dir / TASK.format(task) / f"seed{seed}" for task in (1, 2) for seed in (0, 1)}
    for (task, seed), job in jobs.items():
        state = read_checkpoint(job / "checkpoints", ["trainer_state", "run"])
        assert state["trainer_state"]["_optim_count"] == STEPS
        resumes = [r["step"] for r in state["run"]["resumes"]]
        assert resumes == ([step] if job == killed else []), (task, seed)  # the killed job went on from its step
        if job != killed:  # resume=true in a directory without checkpoints: a fresh start
            assert "resume=true but no checkpoint" in (job / "train.log").read_text()
    assert "resumed from" in (killed / "train.log").read_text()
    spans = [_log_span(job / "train.log") for job in jobs.values()]
    assert any(a[0] < b[1] and b[0] < a[1] for i, a in enumerate(spans) for b in spans[i + 1:]), "nothing overlapped"

    aggregate = [sys.executable, str(ROOT / "examples/sorl/aggregate.py"), str(sweep_dir)]
    done = subprocess.run(aggregate, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "4 finished, 2 failed." in done.stdout and "missing" not in done.stdout
    report = sweep_dir / "report"
    with (report / "environments.csv").open(newline="") as file:
        cells = list(csv.DictReader(file))
    success = {key: _success(job / "scaling" / "scaling.csv") for key, job in jobs.items()}
    assert len(cells) == 4  # N in {1, 2} x M in {1, 2}
    for cell in cells:
        grid = (int(cell["num_samples"]), int(cell["num_steps"]))
        per_seed = [statistics.fmean(success[(task, seed)][grid] for task in (1, 2)) for seed in (0, 1)]
        mean, half = t_interval(per_seed)
        assert (cell["environment"], int(cell["n"])) == ("pointmaze-medium-navigate", 2)
        assert float(cell["mean"]) == pytest.approx(mean)
        assert float(cell["high"]) == pytest.approx(min(mean + half, 1.0))
        assert cell["paper_sorl"] == ""  # pointmaze is not in the paper
    with (report / "tasks.csv").open(newline="") as file:
        assert len(list(csv.DictReader(file))) == 8
    assert (report / "success_vs_steps.png").stat().st_size > 0
    assert os.path.getsize(report / "table.md") > 0

"""Requeue through submitit's checkpointing, for real but on this machine: a tiny paper-sweep job under Hydra's
``submitit_local`` launcher gets submitit's pre-emption signal (USR2) after its first checkpoint; submitit calls
the launcher's ``checkpoint()``, requeues the same job, and the job resumes from its checkpoint. On SLURM the
requeue is ``scontrol requeue`` instead of the local controller's restart; the rest is this same code."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.trainer.configs import ROOT, SCRIPT_ENV, tiny_overrides
from torchrl_sorl.checkpoint import read_checkpoint, saved_steps

pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="needs hydra-submitit-launcher (.[slurm])")

STEPS = 300


def _job_pid(job_dir: Path, process: subprocess.Popen, log: Path) -> int:
    """The trainer's pid (from its output-directory lock) once the job has written a checkpoint."""
    deadline = time.monotonic() + 120
    while True:
        assert process.poll() is None, f"the sweep ended before the job's first checkpoint: {log.read_text()[-3000:]}"
        assert time.monotonic() < deadline, "no checkpoint within 120 s"
        lock = job_dir / ".lock"
        owner = re.match(r"pid (\d+) ", lock.read_text()) if lock.is_file() else None
        if owner and saved_steps(job_dir / "checkpoints"):
            return int(owner.group(1))
        time.sleep(0.01)


def test_a_preempted_submitit_job_is_requeued_and_resumes_from_its_checkpoint(tmp_path):
    sweep_dir, log = tmp_path / "sweep", tmp_path / "sweep.log"
    tiny = [o for o in tiny_overrides(tmp_path / "data", None, steps=STEPS) if not o.startswith("checkpoint.interval=")]
    command = [sys.executable, str(ROOT / "examples/sorl/train.py"), "-m", "+sweep=paper",
               "ogbench=pointmaze-medium-navigate", "task_id=1", "seed=0", *tiny, "checkpoint.interval=50",
               "hydra/launcher=submitit_local", f"hydra.sweep.dir={sweep_dir}"]
    job_dir = sweep_dir / "pointmaze-medium-navigate-singletask-task1-v0" / "seed0"
    with log.open("w") as output:
        sweep = subprocess.Popen(command, cwd=ROOT, env={**SCRIPT_ENV, "OMP_NUM_THREADS": "1"}, stdout=output,
                                 stderr=subprocess.STDOUT)
    os.kill(_job_pid(job_dir, sweep, log), signal.SIGUSR2)  # what SLURM sends signal_delay_s before the end
    assert sweep.wait(timeout=600) == 0, log.read_text()[-3000:]

    state = read_checkpoint(job_dir / "checkpoints", ["trainer_state", "run"])
    assert state["trainer_state"]["_optim_count"] == STEPS and (job_dir / "scaling" / "scaling.csv").is_file()
    (resume,) = state["run"]["resumes"]  # the requeued job went on from the checkpoint the signalled one left
    assert 0 < resume["step"] < STEPS and resume["step"] % 50 == 0
    submitit_log = "".join(p.read_text() for p in (sweep_dir / ".submitit").rglob("*_log.out"))
    for line in ("this job is preempted", "Calling checkpoint method", "Requeued job"):
        assert line in submitit_log

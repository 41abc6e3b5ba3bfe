"""A run owns its output directory and says what a resume restored and changed (real data, real env)."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from tests.trainer.configs import ROOT, compose_cfg, tiny_overrides
from torchrl_sorl.checkpoint import read_checkpoint, saved_steps
from torchrl_sorl.trainer.config_schema import ConfigError
from torchrl_sorl.trainer.loop import train
from torchrl_sorl.trainer.resume import ResumeError
from torchrl_sorl.trainer.run_dir import OutputDirectoryError

QUIET = ["eval.sweep.enabled=false", "eval.final=false"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")


def run(data_dir: Path, out_dir: Path, steps: int, *extra: str) -> dict:
    return train(compose_cfg(tiny_overrides(data_dir, out_dir, steps=steps) + QUIET + list(extra)))


def _snapshot(directory: Path) -> dict[str, int]:
    return {p.name: (p / "manifest.json").stat().st_mtime_ns for p in saved_steps(directory).values()}


def test_a_fresh_run_refuses_a_directory_with_another_runs_checkpoints(data_dir, tmp_path):
    run(data_dir, tmp_path, 8)
    before = _snapshot(tmp_path / "checkpoints")
    assert list(before) == ["checkpoint-000000000004", "checkpoint-000000000008"]
    with pytest.raises(OutputDirectoryError, match="holds 2 checkpoint.*latest: checkpoint-000000000008.*resume=true"):
        run(data_dir, tmp_path, 4)
    assert _snapshot(tmp_path / "checkpoints") == before  # nothing deleted, nothing written
    run(data_dir, tmp_path, 4, "overwrite=true")
    assert list(_snapshot(tmp_path / "checkpoints")) == ["checkpoint-000000000004"]


def test_an_uncreatable_checkpoint_directory_fails_before_any_data_is_made(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoints").write_text("a file where the directory goes")
    data = tmp_path / "data"
    with pytest.raises(ConfigError, match=r"output_dir=.*checkpoints exists and is not a directory"):
        run(data, tmp_path / "run", 4, "checkpoint.interval=0")
    assert not data.exists()


def test_a_second_trainer_is_refused_and_a_killed_ones_lock_is_released(data_dir, tmp_path):
    script = (
        "import time; from pathlib import Path; from torchrl_sorl.trainer.run_dir import own_output_dir\n"
        f"with own_output_dir(Path({str(tmp_path)!r}), resume=False, overwrite=False):\n"
        "    print('locked', flush=True); time.sleep(120)"
    )
    with subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=ROOT) as holder:
        try:
            assert holder.stdout.readline().strip() == "locked"
            with pytest.raises(OutputDirectoryError, match=rf"in use by another trainer \(pid {holder.pid} on "):
                run(data_dir, tmp_path, 4)
        finally:
            holder.kill()  # like kill -9: the kernel drops the lock with the process
    assert run(data_dir, tmp_path, 4)["step"] == 4


def test_resume_applies_and_records_changed_settings(data_dir, tmp_path, caplog):
    run(data_dir, tmp_path, 4, "optim.lr=1e-3")
    with caplog.at_level(logging.INFO, logger="torchrl_sorl.trainer.resume"):
        run(data_dir, tmp_path, 8, "resume=true", "optim.lr=1e-2", "loss.discount=0.9")
    state = read_checkpoint(tmp_path / "checkpoints")
    assert state["trainer_state"]["_optim_count"] == 8
    optimizers = state["trainer_module.optimization_stepper"]["optimizers"]
    groups = [g for opt in optimizers.values() for g in opt["param_groups"]]
    assert groups and all(g["lr"] == 1e-2 for g in groups)  # not the checkpoint's 1e-3
    assert float(state["loss_module"]["_value_estimator.gamma"]) == pytest.approx(0.9)
    assert state["run"]["resumes"] == [{
        "step": 4, "checkpoint": "checkpoint-000000000004",
        "changes": {"loss.discount": [0.99, 0.9], "optim.gradient_steps": [4, 8], "optim.lr": [1e-3, 1e-2]},
    }]
    assert "resume: optim.lr changed from 0.001 to 0.01: the optimisers' learning rate is set" in caplog.text
    assert "resumed from" in caplog.text and "restored networks, target networks, optimiser states" in caplog.text


def test_resume_refuses_a_changed_seed_or_a_passed_budget_and_only_evaluates_at_it(data_dir, tmp_path, caplog):
    run(data_dir, tmp_path, 8)
    before = _snapshot(tmp_path / "checkpoints")
    with pytest.raises(ResumeError, match=r"seed: 0 in the checkpoint, 1 now"):
        run(data_dir, tmp_path, 12, "resume=true", "seed=1")
    with pytest.raises(ResumeError, match=r"optim.gradient_steps=4: the checkpoint .* is already at step 8"):
        run(data_dir, tmp_path, 4, "resume=true")
    with caplog.at_level(logging.INFO, logger="torchrl_sorl.trainer.resume"):
        assert run(data_dir, tmp_path, 8, "resume=true")["step"] == 8
    assert "already at optim.gradient_steps=8: no training, evaluation only" in caplog.text
    assert _snapshot(tmp_path / "checkpoints") == before


def test_a_batch_larger_than_the_dataset_is_noted(data_dir, tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="torchrl_sorl.trainer.loop"):
        run(data_dir, tmp_path, 1, "optim.batch_size=1000", "checkpoint.interval=0")
    assert "optim.batch_size=1000 exceeds the dataset's 118 transitions" in caplog.text

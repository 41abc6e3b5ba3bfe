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
    (tmp_path / "scaling").mkdir()
    (tmp_path / "scaling" / "scaling.csv").write_text("num_steps,num_samples,success_rate\n1,1,0.9\n")  # its report
    run(data_dir, tmp_path, 4, "overwrite=true")  # (this run writes no report: eval.sweep.enabled=false)
    assert list(_snapshot(tmp_path / "checkpoints")) == ["checkpoint-000000000004"]
    assert not (tmp_path / "scaling").exists()  # the earlier run's report does not stand beside this run's checkpoints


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


@pytest.mark.parametrize(("overrides", "params", "unnamed"), [
    (["seed=0,1,2"], {}, None),                                   # the documented multirun
    (["ogbench=cube-single-play", "task_id=1,2", "seed=0,1"], {}, None),  # the task is in the folder's name
    (["seed=0", "loss.max_k_backprop=1,2,8"], {}, "loss.max_k_backprop"),
    (["+sweep=paper", "loss.q_loss_coef=range(1,3)"], {"seed": "range(8)"}, "loss.q_loss_coef"),
    (["eval.sweep.num_samples=[1,8]"], {}, None),                 # a list value, not a sweep
])
def test_a_multirun_whose_jobs_would_share_a_folder_is_named(overrides, params, unnamed):
    from torchrl_sorl.trainer.run_dir import shared_job_folder_problem

    problem = shared_job_folder_problem("multirun/${task.name}/seed${seed}", "hydra.sweep.subdir", overrides, params)
    assert problem is None if unnamed is None else f"the multirun sweeps {unnamed}," in problem
    named = f"multirun/${{task.name}}/k${{{unnamed}}}/seed${{seed}}"  # naming it in the folder clears it
    assert shared_job_folder_problem(named, "hydra.sweep.subdir", overrides, params) is None


def test_the_paper_grid_names_every_key_it_sweeps():
    from hydra import compose
    from omegaconf import OmegaConf

    from tests.trainer.configs import conf_initialized
    from torchrl_sorl.trainer.run_dir import shared_job_folder_problem

    with conf_initialized(["+sweep=paper"]):
        hydra_cfg = compose("config", overrides=["+sweep=paper"], return_hydra_config=True).hydra
    sweep = OmegaConf.to_container(hydra_cfg.sweep, resolve=False)
    params = {k: str(v) for k, v in OmegaConf.to_container(hydra_cfg.sweeper.params).items()}
    assert set(params) == {"ogbench", "task_id", "seed"}
    assert shared_job_folder_problem(f"{sweep['dir']}/{sweep['subdir']}", "hydra.sweep.subdir", ["+sweep=paper"],
                                     params) is None
    assert "loss.q_loss_coef" in shared_job_folder_problem(f"{sweep['dir']}/{sweep['subdir']}", "hydra.sweep.subdir",
                                                           ["+sweep=paper", "loss.q_loss_coef=1,10"], params)


def test_train_py_refuses_a_multirun_whose_jobs_would_share_a_folder(tmp_path):
    """The real script under Hydra's multirun: refused before any data is read or made."""
    out = subprocess.run([sys.executable, "examples/sorl/train.py", "-m", "loss.max_k_backprop=1,2",
                          f"hydra.sweep.dir={tmp_path / 'sweep'}", f"task.dataset_dir={tmp_path / 'data'}"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode != 0
    assert "the multirun sweeps loss.max_k_backprop, but its job folders" in out.stderr
    assert not (tmp_path / "data").exists() and not list((tmp_path / "sweep").rglob("checkpoints"))


def test_resume_past_a_damaged_newest_checkpoint_names_the_newest_intact_one(data_dir, tmp_path):
    import os

    from torchrl_sorl.checkpoint import CheckpointError

    run(data_dir, tmp_path, 8)
    newest = saved_steps(tmp_path / "checkpoints")[8]
    tensor = max(newest.glob("components/*-loss_module/state/tensor_*.memmap"), key=lambda p: p.stat().st_size)
    os.truncate(tensor, tensor.stat().st_size // 2)  # a copy cut short
    with pytest.raises(CheckpointError, match=r"digest.*The newest intact checkpoint is checkpoint-000000000004 "
                                              r"\(step 4\): move checkpoint-000000000008 out"):
        run(data_dir, tmp_path, 12, "resume=true")

"""The sweep and launcher configs compose through Hydra: the paper grid, stable job directories, the joblib and
submitit (SLURM) launchers with the plugins installed, the Ray launcher against the plugin's schema."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest
import torch
from hydra import compose
from hydra.core.config_store import ConfigStore
from hydra.utils import instantiate
from omegaconf import OmegaConf

from sorl_lab.published import PUBLISHED_SUCCESS
from sorl_lab.sweep_runs import expected_jobs
from tests.trainer.configs import CONF, compose_cfg, conf_initialized
from torchrl_sorl.trainer.config_schema import ConfigError, validate_train_config


def _compose(*overrides: str):
    with conf_initialized(list(overrides)):  # TorchRL's clashing ConfigStore groups (loss, ...) hidden
        return compose("config", overrides=list(overrides), return_hydra_config=True)


def test_paper_sweep_is_the_papers_grid_with_stable_resumable_job_directories(tmp_path):
    cfg = _compose("+sweep=paper")
    assert cfg.resume is True and cfg.overwrite is False
    assert list(cfg.eval.sweep.num_steps) == [1, 2, 4, 8] and cfg.eval.sweep.num_episodes == 50
    assert OmegaConf.to_container(cfg.hydra.sweep)["subdir"] == "${task.name}/seed${seed}"  # no timestamp, no job id
    multirun = tmp_path / "multirun.yaml"
    OmegaConf.save(cfg, multirun)
    jobs = expected_jobs(multirun)
    assert len(jobs) == 8 * 5 * 8
    environments = {job[0].removeprefix("ogbench=") for job in jobs}
    assert environments == set(PUBLISHED_SUCCESS)
    assert all((CONF / "ogbench" / f"{env}.yaml").is_file() for env in environments)
    assert {job[2] for job in jobs} == {f"seed={s}" for s in range(8)}


def test_a_command_line_value_replaces_the_grids_list(tmp_path):
    cfg = _compose("+sweep=paper")
    OmegaConf.update(cfg, "hydra.overrides.task", ["+sweep=paper", "ogbench=cube-single-play", "seed=0,1"])
    OmegaConf.save(cfg, tmp_path / "multirun.yaml")
    jobs = expected_jobs(tmp_path / "multirun.yaml")
    assert len(jobs) == 5 * 2 and {job[0] for job in jobs} == {"ogbench=cube-single-play"}


def _job(sweep: str, tmp_path: Path) -> dict:
    """One job of ``sweep`` as the trainer receives it (a pointmaze task: its data can be generated here)."""
    return compose_cfg([f"+sweep={sweep}", "ogbench=pointmaze-medium-navigate", "task_id=2", "seed=5",
                        f"output_dir={tmp_path / 'out'}", f"task.dataset_dir={tmp_path / 'data'}"])


def test_a_paper_sweep_job_passes_the_trainers_validation(tmp_path):
    validate_train_config(_job("paper", tmp_path))


def test_the_paper_grids_jobs_share_one_compile_cache(tmp_path):
    """Each job compiles (compile.enabled=auto at 1M updates) into the sweep's one cache, not its own folder."""
    caches = set()
    for env, task_id, seed in (("pointmaze-medium-navigate", 2, 0), ("cube-single-play", 1, 3)):
        out = tmp_path / "sweeps/paper" / f"{env}-singletask-task{task_id}-v0" / f"seed{seed}"
        job = compose_cfg(["+sweep=paper", f"ogbench={env}", f"task_id={task_id}", f"seed={seed}", f"output_dir={out}"])
        assert job["compile"]["enabled"] == "auto" and job["optim"]["gradient_steps"] == 1_000_000
        caches.add(Path(job["compile"]["cache_dir"]).resolve())
    assert caches == {tmp_path / "sweeps/paper/compile_cache"}


def test_gpu_recipe_is_the_paper_sweep_on_cuda_with_the_fast_update(tmp_path):
    cfg = _compose("+sweep=paper_gpu")
    assert cfg.device == "cuda" and cfg.replay_buffer.storage == "device"
    assert (cfg.compile.fused, cfg.compile.precision, cfg.compile.cudagraph) == (True, "bf16", True)
    assert cfg.compile.enabled is False  # not compile=auto on top of the CUDA graphs: that pair is untried
    assert cfg.hydra.sweeper.params == _compose("+sweep=paper").hydra.sweeper.params
    job = _job("paper_gpu", tmp_path)
    if torch.cuda.is_available():
        validate_train_config(job)
    else:  # every key and combination is valid; only the device is missing here
        with pytest.raises(ConfigError, match=r"\(1 problem\(s\)\):\n  device='cuda': allowed"):
            validate_train_config(job)


def test_local_launcher_is_joblib():
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="needs hydra-joblib-launcher (.[sweep-local])")
    launcher = _compose("+sweep=paper", "hydra/launcher=local", "hydra.launcher.n_jobs=3").hydra.launcher
    assert launcher._target_.endswith("JoblibLauncher") and launcher.n_jobs == 3


def test_slurm_launcher_requeues_through_submitits_checkpoint():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="needs hydra-submitit-launcher (.[slurm])")
    import submitit

    cfg = _compose("+sweep=paper_gpu", "hydra/launcher=slurm", "hydra.launcher.partition=gpu",
                   "hydra.launcher.gpus_per_node=1")  # the command docs/sweeps.md gives
    launcher_cfg = cfg.hydra.launcher
    assert launcher_cfg._target_.endswith("SlurmLauncher") and launcher_cfg.partition == "gpu"
    assert launcher_cfg.max_num_timeout > 0 and launcher_cfg.gpus_per_node == 1
    launcher = instantiate(launcher_cfg)
    # on SLURM's pre-emption / time-out signal submitit calls this and requeues the same job with the same
    # overrides; the job's fixed directory and resume=true make it continue from its last checkpoint
    resubmission = launcher.checkpoint(["ogbench=scene-play", "task_id=1", "seed=0"], "hydra.sweep.dir", 0, "id", {})
    assert isinstance(resubmission, submitit.helpers.DelayedSubmission) and resubmission.function is launcher
    assert resubmission.args[0] == ["ogbench=scene-play", "task_id=1", "seed=0"]


@dataclasses.dataclass
class _RayConf:
    init: dict[str, Any] = dataclasses.field(default_factory=lambda: {"address": None})
    remote: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class _RaySchema:
    """hydra-ray-launcher 1.2's ``RayLauncherConf`` (``hydra_plugins/hydra_ray_launcher/_config.py``)."""

    _target_: str = "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher"
    ray: _RayConf = dataclasses.field(default_factory=_RayConf)


def test_ray_launcher_config_fits_the_ray_plugins_schema():
    """Against the real plugin where it is installed, else against a copy of its schema (not installed in CI:
    ray is large and pins cloudpickle<3, which joblib's launcher cannot share)."""
    repo = ConfigStore.instance().repo["hydra"]["launcher"]
    stand_in = "ray.yaml" not in repo
    if stand_in:
        ConfigStore.instance().store(group="hydra/launcher", name="ray", node=_RaySchema)
    try:
        launcher = _compose("+sweep=paper_gpu", "hydra/launcher=ray_cluster",
                            "hydra.launcher.ray.remote.num_gpus=1").hydra.launcher
    finally:
        if stand_in:
            del repo["ray.yaml"]
    assert launcher._target_ == _RaySchema._target_
    assert launcher.ray.init.address == "auto" and launcher.ray.remote.num_gpus == 1
    assert set(launcher) == {"_target_", "ray"} and set(launcher.ray) == {"init", "remote"}


def test_every_launcher_config_names_a_plugin_config():
    names = sorted(p.stem for p in Path(CONF, "hydra", "launcher").glob("*.yaml"))
    assert names == ["local", "ray_cluster", "slurm"]
    parents = {name: OmegaConf.load(CONF / "hydra" / "launcher" / f"{name}.yaml").defaults[0] for name in names}
    assert parents == {"local": "joblib", "ray_cluster": "ray", "slurm": "submitit_slurm"}

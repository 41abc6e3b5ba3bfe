"""One config per OGBench environment (``ogbench=<environment> task_id=<N>``); ``task=<full name>`` still works."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.trainer.configs import CONF, ROOT, SCRIPT_ENV, compose_cfg
from torchrl_sorl.trainer.task_override import expand_task_overrides

OGBENCH_DEFAULT_TASK = {"cube-single-play": 2, "cube-double-play": 2, "scene-play": 2, "antsoccer-arena-navigate": 4}


def test_environment_and_task_id_compose_the_task_name_and_its_settings():
    cfg = compose_cfg(["ogbench=cube-single-play", "task_id=2", "output_dir=/x"])
    assert cfg == compose_cfg(["task=cube-single-play-singletask-task2", "output_dir=/x"])
    assert cfg["task"]["name"] == "cube-single-play-singletask-task2-v0"
    assert (cfg["loss"]["discount"], cfg["loss"]["q_agg"], cfg["loss"]["q_loss_coef"]) == (0.99, "mean", 10.0)
    assert compose_cfg(["task=cube-single-play-singletask-task2-v0", "output_dir=/x"]) == cfg  # gym id too


@pytest.mark.parametrize("env", sorted(p.stem for p in (CONF / "ogbench").glob("*.yaml") if p.stem != "default"))
def test_each_environment_defaults_to_ogbench_s_default_task(env):
    cfg = compose_cfg([f"ogbench={env}", "output_dir=/x"])
    task_id = OGBENCH_DEFAULT_TASK.get(env, 1)
    assert (cfg["task_id"], cfg["task"]["name"]) == (task_id, f"{env}-singletask-task{task_id}-v0")
    assert compose_cfg([f"task={env}-singletask", "output_dir=/x"]) == cfg


def test_the_embedded_default_is_unchanged():
    cfg = compose_cfg(["output_dir=/x"])
    assert cfg == compose_cfg(["task=default", "output_dir=/x"]) == compose_cfg(["ogbench=default", "output_dir=/x"])
    assert cfg["task"]["name"] == "pointmaze-medium-navigate-singletask-task3-v0"
    assert cfg["network"]["actor_hidden"] == [128, 128, 128] and cfg["optim"]["gradient_steps"] == 15000


def test_task_overrides_expand_and_bad_names_are_refused():
    assert expand_task_overrides(["seed=1", "task=scene-play-singletask-task1,scene-play-singletask-task3"]) == [
        "seed=1", "ogbench=scene-play", "task_id=1,3",
    ]
    with pytest.raises(ValueError, match="must stay in one environment"):
        expand_task_overrides(["task=scene-play-singletask-task1,cube-single-play-singletask-task1"])
    with pytest.raises(ValueError, match=r"task='cube-single-play': expected <environment>-singletask-task<N>"):
        expand_task_overrides(["task=cube-single-play"])


@pytest.mark.parametrize(("override", "error"), [
    ("task=not-a-task", "error: task='not-a-task': expected"),
    ("optim.optimizer=reference", "error: optim.optimizer: renamed optim.optimizer_mode"),  # the old name
])
def test_the_script_refuses_a_bad_task_name_or_an_old_key_without_a_traceback(override, error):
    run = subprocess.run(
        [sys.executable, str(ROOT / "examples/sorl/train.py"), override],
        capture_output=True, text=True, timeout=300, cwd=ROOT, env=SCRIPT_ENV,
    )
    assert run.returncode == 2
    assert run.stderr.startswith(error) and "Traceback" not in run.stderr


def _hydra_compose(overrides: list[str]) -> dict:
    """``hydra.compose`` over ``conf/`` as a user calls it: no rewriting of ``task=`` first."""
    from hydra import compose
    from omegaconf import OmegaConf

    from tests.trainer.configs import conf_initialized

    with conf_initialized([]):
        return OmegaConf.to_container(compose(config_name="config", overrides=overrides), resolve=True)


@pytest.mark.parametrize("loss", ["sorl", "fql"])
def test_compose_api_task_gives_that_environment_s_settings(loss):
    """The issue's case: compose-API ``task=antmaze-giant-...-task1`` once gave the default loss settings."""
    extra = ["output_dir=/x", *(["loss=fql"] if loss == "fql" else [])]
    cfg = _hydra_compose(["task=antmaze-giant-navigate-singletask-task1", *extra])
    assert cfg == compose_cfg(["ogbench=antmaze-giant-navigate", "task_id=1", *extra])
    assert (cfg["loss"]["discount"], cfg["loss"]["q_agg"]) == (0.995, "min")
    if loss == "sorl":
        assert cfg["loss"]["q_loss_coef"] == 500.0 and cfg["optim"]["optimizer_mode"] == "reference"
    assert _hydra_compose(["task=scene-play-singletask-task4-v0", *extra]) == compose_cfg(
        ["ogbench=scene-play", "task_id=4", *extra])
    assert _hydra_compose(["task=scene-play-singletask", *extra])["task_id"] == 2


def test_compose_api_refuses_a_task_it_does_not_know():
    from hydra.errors import MissingConfigException

    with pytest.raises(MissingConfigException, match=r"Could not find 'task/antmaze-giant-navigate'"):
        _hydra_compose(["task=antmaze-giant-navigate"])


def test_the_config_tree_is_package_data_and_the_top_level_conf_is_a_link_to_it():
    """One tree: ``torchrl_sorl/conf/`` ships in the wheel (tests/test_wheel.py); ``conf`` in a checkout points there."""
    from torchrl_sorl.trainer.config_schema import CONF_DIR

    assert CONF_DIR == ROOT / "torchrl_sorl" / "conf" and (CONF_DIR / "config.yaml").is_file()
    assert (ROOT / "conf").is_symlink() and (ROOT / "conf").resolve() == CONF_DIR.resolve()


def test_every_setting_is_declared_once_and_yaml_only_changes_values():
    """conf/'s defaults are the declarations' (SORLLoss's / SORLUpdater's signatures); loss/sorl.yaml sets none."""
    from torchrl_sorl import SORLLoss
    from torchrl_sorl.trainer.config_schema import LOSSES, TRAIN, SORLLossSettings, default_of
    from torchrl_sorl.update import SORLUpdater

    assert "discount:" not in (CONF / "loss/sorl.yaml").read_text()
    cfg = compose_cfg(["ogbench=pointmaze-medium-navigate", "output_dir=/x"])
    assert cfg["loss"]["q_loss_coef"] == default_of(SORLLoss, "q_loss_coef") == SORLLossSettings.q_loss_coef
    assert cfg["optim"]["lr"] == default_of(SORLUpdater, "lr") and cfg["optim"]["optimizer_mode"] == "separate"
    assert "loss.discount" in LOSSES["sorl"] and "optim.optimizer_mode" in TRAIN


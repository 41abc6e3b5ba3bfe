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


def test_the_script_refuses_a_bad_task_name_without_a_traceback():
    run = subprocess.run(
        [sys.executable, str(ROOT / "examples/sorl/train.py"), "task=not-a-task"],
        capture_output=True, text=True, timeout=300, cwd=ROOT, env=SCRIPT_ENV,
    )
    assert run.returncode == 2
    assert run.stderr.startswith("error: task='not-a-task': expected") and "Traceback" not in run.stderr

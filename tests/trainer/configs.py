"""Composed trainer configs for tests: the real ``conf/`` (package data) with overrides that make a run take seconds."""

from __future__ import annotations

import os
from pathlib import Path

from torchrl_sorl.trainer.config_schema import CONF_DIR, compose_train_config, conf_initialized  # noqa: F401

ROOT = Path(__file__).resolve().parents[2]
CONF = CONF_DIR  # torchrl_sorl/conf/, package data (the top-level conf is a symlink to it)
#: For scripts run as subprocesses: import this checkout's package, not whichever one the venv has installed.
SCRIPT_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def tiny_overrides(data_dir: Path, out_dir: Path | None, steps: int = 12, loss: str = "sorl") -> list[str]:
    """A run of ``steps`` updates on 2 generated pointmaze episodes, with 16-unit networks and 1-episode evals.

    ``out_dir=None`` leaves ``output_dir`` to Hydra (a multirun job's ``hydra.sweep.dir``/``subdir``).
    ``loss="fql"`` trains FQL, evaluated at M = 1 only (its one-step policy).
    """
    if loss == "fql":
        return ["loss=fql", *tiny_overrides(data_dir, out_dir, steps), "eval.num_steps=[1]", "eval.sweep.num_steps=[1]"]
    return [
        *([f"output_dir={out_dir}"] if out_dir is not None else []),
        f"task.dataset_dir={data_dir}",
        "task.generate.num_episodes=2",
        "task.generate.max_episode_steps=60",
        "task.generate.num_workers=1",
        "network.actor_hidden=[16]",
        "network.critic_hidden=[16]",
        f"optim.gradient_steps={steps}",
        "optim.batch_size=32",
        "eval.interval=0",
        "eval.num_episodes=1",
        "eval.num_envs=1",
        "eval.num_steps=[1,2,4,8]",
        "eval.sweep.num_steps=[1,2]",
        "eval.sweep.num_samples=[1,2]",
        "eval.sweep.num_episodes=1",
        "checkpoint.interval=4",
        "checkpoint.keep_last=2",
        "logger.log_interval=4",
        "logger.progress=false",
        "compile.enabled=false",  # compile=auto's timing would make a test's run depend on the machine's load
    ]


def compose_cfg(overrides: list[str], config_name: str = "config") -> dict:
    """The resolved config as plain containers, as ``examples/sorl/train.py`` passes it to ``train``
    (``task=<name>`` expanded as the script does; the library's :func:`compose_train_config`)."""
    return compose_train_config(overrides, config_name)

"""Composed trainer configs for tests: the real ``conf/`` with overrides that make a run take seconds."""

from __future__ import annotations

import os
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_sorl.trainer.task_override import expand_task_overrides

ROOT = Path(__file__).resolve().parents[2]
CONF = ROOT / "conf"
#: For scripts run as subprocesses: import this checkout's package, not whichever one the venv has installed.
SCRIPT_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def tiny_overrides(data_dir: Path, out_dir: Path, steps: int = 12) -> list[str]:
    """A run of ``steps`` updates on 2 generated pointmaze episodes, with 16-unit networks and 1-episode evals."""
    return [
        f"output_dir={out_dir}",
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
    ]


def compose_cfg(overrides: list[str], config_name: str = "config") -> dict:
    """The resolved config as plain containers, as ``examples/sorl/train.py`` passes it to ``train``.

    ``task=<name>`` overrides are expanded as the script does (``ogbench=<environment> task_id=<N>``).
    """
    overrides = expand_task_overrides(overrides)
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return OmegaConf.to_container(compose(config_name=config_name, overrides=overrides), resolve=True)

"""Composed trainer configs for tests: the real ``conf/`` (package data) with overrides that make a run take seconds."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from torchrl_sorl.trainer.config_schema import CONF_DIR  # (stores the defaults conf/ lists)
from torchrl_sorl.trainer.task_override import expand_task_overrides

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
    ]


def compose_cfg(overrides: list[str], config_name: str = "config") -> dict:
    """The resolved config as plain containers, as ``examples/sorl/train.py`` passes it to ``train``.

    ``task=<name>`` overrides are expanded as the script does (``ogbench=<environment> task_id=<N>``).
    """
    overrides = expand_task_overrides(overrides)
    with conf_initialized(overrides):
        return OmegaConf.to_container(compose(config_name=config_name, overrides=overrides), resolve=True)


@contextlib.contextmanager
def conf_initialized(overrides: list[str]) -> Iterator[None]:
    """Hydra initialised on ``conf/`` with the ConfigStore groups that would clash hidden (below)."""
    plain_keys = {o.split("=", 1)[0] for o in overrides if "=" in o and "." not in o.split("=", 1)[0]}
    groups = {path.name for path in CONF.iterdir() if path.is_dir() and path.name != "hydra"}  # hydra/: Hydra's own
    with _store_groups_hidden(plain_keys | groups), initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        yield


@contextlib.contextmanager
def _store_groups_hidden(names: set[str]) -> Iterator[None]:
    """Hide Hydra ConfigStore groups named like plain config keys or like ``conf/``'s own groups while composing.

    Once a test imported ``torchrl_sorl.trainer.torchrl_configs``, TorchRL's groups (``checkpoint``, ``env``, ``loss``,
    ...) are in this process's ConfigStore: ``checkpoint=<path>`` (``conf/evaluate.yaml``'s key) would be read as
    a group choice, and ``conf/loss/sorl.yaml`` would be merged with the stored ``loss/sorl`` dataclass as its
    schema. The scripts run in their own processes, where that cannot happen (they never import those configs).
    """
    repo = ConfigStore.instance().repo
    hidden = {name: repo.pop(name) for name in names if name in repo}
    try:
        yield
    finally:
        repo.update(hidden)

"""Find or make a task's dataset, and its environment, from its config (the loss is its method's, :mod:`torchrl_sorl.methods`)."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase

from torchrl_sorl.data import (
    OGBenchName,
    generate_ogbench_dataset,
    load_arrays,
    load_minari,
    load_ogbench,
)
from torchrl_sorl.data.ogbench import dataset_file
from torchrl_sorl.data.validation import check_widths
from torchrl_sorl.envs import acts_in_unit_box, make_gym_env, make_minari_env, make_ogbench_env

__all__ = ["check_dataset_matches_env", "dataset_path", "load_task_dataset", "load_validation_dataset", "make_task_env",
           "task_source"]

log = logging.getLogger(__name__)

# OGBench datasets whose generators ship inside the ``ogbench`` package (ant/humanoid need downloaded experts)
GENERATABLE_PREFIXES = ("cube-", "scene-", "puzzle-", "pointmaze-")


def task_source(task: Mapping[str, Any]) -> str:
    """Where a task's data comes from (``task.source``): ``"ogbench"`` (an OGBench single task, its file official or
    generated), ``"minari"`` (a Minari dataset, evaluated in the environment it recovers) or ``"arrays"`` (a
    ``.npz`` of transition arrays, ``torchrl_sorl.data.load_arrays``, evaluated in the gymnasium env ``task.env``).

    >>> task_source({"name": "cube-single-play-singletask-task2-v0"})
    'ogbench'
    """
    return task.get("source") or "ogbench"


def make_task_env(task: Mapping[str, Any], *, num_envs: int = 1, seed: int | None = None,
                  render: bool = False) -> EnvBase:
    """The environment a task is evaluated in: its OGBench simulator, the one its Minari dataset recovers, or the
    registered gymnasium env ``task.env`` of a transition-arrays file.

    >>> make_task_env({"name": "pointmaze-medium-navigate-singletask-task1-v0"}).batch_size
    torch.Size([])
    """
    source = task_source(task)
    if source != "ogbench" and render:
        raise ValueError(f"videos are recorded in OGBench's simulators only (task.source={source})")
    if source == "minari":
        return make_minari_env(task["name"], num_envs=num_envs, seed=seed, download=bool(task.get("download", False)))
    if source == "arrays":
        return make_gym_env(task["env"], num_envs=num_envs, seed=seed)
    return make_ogbench_env(task["name"], num_envs=num_envs, seed=seed, render=render)


def dataset_path(task: Mapping[str, Any]) -> Path:
    """The task's ``.npz``: ``<dataset_dir>/<dataset>.npz``, or for a locally generated one
    ``<dataset_dir>/<dataset>-<episodes>ep-<steps>steps-seed<seed>[-noise<noise>]/<dataset>.npz`` (a change of
    generation settings never reuses a stale file).

    Examples:
        >>> dataset_path({"name": "cube-single-play-singletask-task2-v0", "dataset_dir": "/d"}).as_posix()
        '/d/cube-single-play-v0.npz'
    """
    dataset = OGBenchName.parse(task["name"]).dataset
    root = Path(task["dataset_dir"]).expanduser()
    generate = task.get("generate") or {}
    if not generate.get("enabled", False):
        return root / f"{dataset}.npz"
    episodes = generate.get("num_episodes") or "default"
    steps = generate.get("max_episode_steps") or "default"
    noise = "" if generate.get("noise") is None else f"-noise{float(generate['noise']):g}"
    return root / f"{dataset}-{episodes}ep-{steps}steps-seed{int(generate.get('seed', 0))}{noise}" / f"{dataset}.npz"


def load_task_dataset(task: Mapping[str, Any], *, batch_size: int, storage: str, device=None) -> TensorDictReplayBuffer:
    """The task's transitions as a replay buffer; generates the dataset locally once if allowed and missing.

    ``task.generate`` (``num_episodes``, ``max_episode_steps``, ``seed``, ``num_workers``, ``noise``) makes the dataset with
    OGBench's own oracles when the file is absent; ``task.download=true`` fetches the official file instead.
    """
    if task_source(task) == "minari":
        return load_minari(task["name"], storage=storage, device=device, batch_size=batch_size,
                           download=bool(task.get("download", False)))
    if task_source(task) == "arrays":  # clipped to [-1, 1] only where the env acts there (else the data's units)
        env = make_task_env(task)
        try:
            unit = acts_in_unit_box(env.action_spec)
        finally:
            env.close()
        return load_arrays(task["name"], storage=storage, device=device, batch_size=batch_size, clip=unit)
    path = dataset_path(task)
    dataset = OGBenchName.parse(task["name"]).dataset
    generate = task.get("generate") or {}
    if not path.is_file() and generate.get("enabled", False):
        if not dataset.startswith(GENERATABLE_PREFIXES):
            raise ValueError(
                f"{dataset} cannot be generated here (its data comes from trained experts); "
                f"download it (task.download=true) or put {path.name} in {path.parent}."
            )
        log.info("generating %s into %s (once; cached afterwards)", dataset, path)
        path.parent.mkdir(parents=True, exist_ok=True)
        generate_ogbench_dataset(
            dataset, path,
            num_episodes=generate.get("num_episodes"),
            max_episode_steps=generate.get("max_episode_steps"),
            seed=int(generate.get("seed", 0)),
            num_workers=int(generate.get("num_workers", 1)),
            noise=generate.get("noise"),
        )
    return load_ogbench(
        task["name"], dataset_path=path, storage=storage, device=device, batch_size=batch_size,
        download=bool(task.get("download", False)),
    )


def load_validation_dataset(
    task: Mapping[str, Any], *, batch_size: int, storage: str, device=None
) -> TensorDictReplayBuffer | None:
    """The task's ``-val`` split beside :func:`dataset_path`, or ``None`` (logged) when there is no such file.

    Call it after :func:`load_task_dataset`: OGBench's downloader and this project's generator write both splits.

    Examples:
        >>> load_validation_dataset({"name": "cube-single-play-singletask-task2-v0", "dataset_dir": "/nowhere"},
        ...                         batch_size=256, storage="memory") is None
        True
    """
    if task_source(task) != "ogbench":
        log.info("a %s dataset has no validation split: validation losses are not computed", task_source(task))
        return None
    train_path = dataset_path(task)
    path = dataset_file(task["name"], dataset_path=train_path, split="val")
    if not path.is_file():
        log.info("no validation split %s: validation losses are not computed", path)
        return None
    return load_ogbench(
        task["name"], dataset_path=train_path, split="val", storage=storage, device=device, batch_size=batch_size
    )


def check_dataset_matches_env(data: TensorDictBase, env: EnvBase, task: Mapping[str, Any]) -> None:
    """Raise ``ValueError`` naming the dataset file if its observation or action width differs from the env's.

    Examples:
        >>> # check_dataset_matches_env(buffer[:], make_ogbench_env(task["name"]), task)
    """
    found = {key: data.get(key).shape[-1] for key in ("observation", "action")}
    expected = {"observation": env.observation_spec_unbatched["observation"].shape[-1],
                "action": env.action_spec_unbatched.shape[-1]}
    check_widths(found, expected, source=task["name"] if task_source(task) != "ogbench" else str(dataset_path(task)),
                 env=f"the environment of task.name={task['name']!r}")

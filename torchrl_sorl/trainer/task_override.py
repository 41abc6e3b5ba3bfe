"""``task=<OGBench task name>`` on the command line, as the per-environment configs' two overrides.

The trainer's configs are one file per environment (``conf/ogbench/<environment>.yaml``, the per-environment
settings of Espinosa-Dice et al., arXiv 2505.22866) with the task number as ``task_id``; a full task name such as
``task=cube-single-play-singletask-task2`` means ``ogbench=cube-single-play task_id=2``. ``examples/sorl/train.py``
rewrites it before Hydra parses its command line (:func:`expand_task_overrides`, which names a bad task in one
line); ``hydra.compose(overrides=["task=..."])`` selects the same through the ``task`` group options that
:func:`register_task_options` stores (a name that is not one fails: ``Could not find 'task/<name>'``).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence

from hydra.core.config_store import ConfigStore

__all__ = ["expand_task_overrides", "register_task_options"]

#: OGBench's single-task environments have tasks 1-5.
TASK_IDS = range(1, 6)
#: The old command-line key -> its name now (``examples/sorl/train.py`` refuses the old one in one line).
RENAMED = {"optim.optimizer": "optim.optimizer_mode"}

_TASK = re.compile(r"(?P<env>[a-z0-9-]+?)-singletask(?:-task(?P<task_id>\d+))?(?:-v\d+)?")


def _parse(name: str) -> tuple[str, str | None]:
    if name == "default":
        return "default", None
    match = _TASK.fullmatch(name)
    if match is None:
        raise ValueError(
            f"task={name!r}: expected <environment>-singletask-task<N> (e.g. cube-single-play-singletask-task2), "
            "<environment>-singletask (OGBench's default task) or default; or pass ogbench=<environment> task_id=<N>"
        )
    return match["env"], match["task_id"]


def expand_task_overrides(overrides: Sequence[str]) -> list[str]:
    """Replace each ``task=<name>`` (a comma list sweeps task numbers of one environment) with its overrides.

    Examples:
        >>> expand_task_overrides(["task=cube-single-play-singletask-task2", "seed=3"])
        ['ogbench=cube-single-play', 'task_id=2', 'seed=3']
        >>> expand_task_overrides(["task=scene-play-singletask-task1,scene-play-singletask-task4"])
        ['ogbench=scene-play', 'task_id=1,4']
        >>> expand_task_overrides(["task=default"])
        ['ogbench=default']
    """
    expanded: list[str] = []
    for override in overrides:
        key, _, value = override.partition("=")
        if key in RENAMED:  # (+key=... reaches the config check, which says the same)
            raise ValueError(f"{key}: renamed {RENAMED[key]}")
        if key != "task":
            expanded.append(override)
            continue
        parsed = [_parse(name) for name in value.split(",")]
        envs = sorted({env for env, _ in parsed})
        task_ids = [task_id for _, task_id in parsed if task_id is not None]
        if len(envs) > 1 or (task_ids and len(task_ids) != len(parsed)):
            raise ValueError(
                f"task={value}: a sweep over task names must stay in one environment and name every task number "
                f"(got environments {envs}); sweep environments with ogbench=<a>,<b> task_id=<N>,..."
            )
        expanded.append(f"ogbench={envs[0]}")
        if task_ids:
            expanded.append(f"task_id={','.join(task_ids)}")
    return expanded


def register_task_options(environments: Iterable[str]) -> None:
    """Store a ``task`` group option for every task name :func:`expand_task_overrides` accepts in ``environments``
    (``<env>-singletask-task<N>``, ``<env>-singletask``, each also with ``-v0``, and ``default``), each the same
    ``ogbench=<env> task_id=<N>`` overrides.

    >>> register_task_options(["scene-play"]); "scene-play-singletask-task4-v0.yaml" in ConfigStore.instance().repo["task"]
    True
    """
    cs = ConfigStore.instance()
    for env in environments:
        names = {"default": None} if env == "default" else {f"{env}-singletask": None}
        names.update({f"{env}-singletask-task{task_id}": task_id for task_id in ([] if env == "default" else TASK_IDS)})
        for name, task_id in names.items():
            node = {"defaults": [{"override /ogbench": env}], **({"task_id": task_id} if task_id else {})}
            for alias in {name, f"{name}-v0"} if env != "default" else {name}:
                cs.store(group="task", name=alias, package="_global_", node=node)

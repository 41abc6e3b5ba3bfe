"""``task=<OGBench task name>`` on the command line, as the per-environment configs' two overrides.

The trainer's configs are one file per environment (``conf/ogbench/<environment>.yaml``, the per-environment
settings of Espinosa-Dice et al., arXiv 2505.22866) with the task number as ``task_id``; a full task name such as
``task=cube-single-play-singletask-task2`` becomes ``ogbench=cube-single-play task_id=2`` before Hydra composes.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

__all__ = ["expand_task_overrides"]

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

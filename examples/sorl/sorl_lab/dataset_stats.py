"""Summary statistics of an OGBench file, to compare a generated dataset with OGBench's own.

Used by ``examples/sorl/compare_dataset.py`` (``info``, ``compare``) and the comparison in ``docs/data.md``.


>>> s = npz_statistics("cube-single-play-v0.npz", task_env="cube-single-singletask-task2-v0")  # doctest: +SKIP
>>> sorted(s)  # doctest: +SKIP
['action_mean', 'action_std', 'episode_length_max', ...]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from torchrl_sorl.data.ogbench import INFO_KEYS, ogbench_env_id, read_npz, relabel
from torchrl_sorl.data.ogbench import (
    task_env as task_env_for,  # ``task_env`` is npz_statistics' argument
)


def npz_statistics(path: str | Path, task_env: str | None = None) -> dict[str, object]:
    """Shapes, episode lengths, per-dim action mean/std and, for ``task_env``, success frequencies.

    ``task_env`` is an environment id or the dataset-style single-task name the trainer takes
    (``pointmaze-medium-navigate-singletask-task3-v0``: :func:`~torchrl_sorl.data.ogbench.ogbench_env_id`);
    a file whose observation or action width is not that environment's is refused.

    ``success_rate_states``: fraction of states where the single task is solved;
    ``success_rate_episodes``: fraction of trajectories that solve it at least once.

    >>> npz_statistics("pointmaze-medium-navigate-v0.npz")["num_episodes"]  # doctest: +SKIP
    1000
    """
    data = read_npz(path)
    ends = np.flatnonzero(data["terminals"])
    lengths = np.diff(np.concatenate([[-1], ends]))
    actions = data["actions"].astype(np.float64)
    stats: dict[str, object] = {
        "path": str(path),
        "keys": {k: f"{v.dtype}{list(v.shape)}" for k, v in data.items()},
        "num_states": len(data["terminals"]),
        "num_episodes": len(ends),
        "episode_length_mean": float(lengths.mean()),
        "episode_length_min": int(lengths.min()),
        "episode_length_max": int(lengths.max()),
        "action_mean": actions.mean(0).round(4).tolist(),
        "action_std": actions.std(0).round(4).tolist(),
        "action_abs_ge_1_fraction": float((np.abs(actions) >= 1.0).mean()),
    }
    if task_env is not None:
        env_id = ogbench_env_id(task_env)
        env = task_env_for(env_id, data, source=str(path))
        _, masks = relabel(env_id, {k: v for k, v in data.items() if k in INFO_KEYS}, env)
        success = masks == 0
        episode_of = np.repeat(np.arange(len(ends)), lengths)
        stats["task"] = task_env
        stats["success_rate_states"] = float(success.mean())
        stats["success_rate_episodes"] = float(
            np.bincount(episode_of, weights=success).astype(bool).mean()
        )
    return stats


def comparison_table(a: dict[str, object], b: dict[str, object], names: tuple[str, str]) -> str:
    """A markdown table comparing two :func:`npz_statistics` results side by side.

    >>> s = {"num_episodes": 1, "episode_length_mean": 2.0, "action_mean": [0.0], "action_std": [1.0]}
    >>> print(comparison_table(s, s, ("ref", "ours")).splitlines()[0])
    | statistic | ref | ours |
    """
    rows = [f"| statistic | {names[0]} | {names[1]} |", "|---|---|---|"]
    for key in ("num_episodes", "episode_length_mean", "success_rate_states", "success_rate_episodes",
                "action_abs_ge_1_fraction"):  # fmt: skip
        if key in a and key in b:
            rows.append(f"| {key} | {a[key]:.4g} | {b[key]:.4g} |")
    for key in ("action_mean", "action_std"):
        for dim, (x, y) in enumerate(zip(a[key], b[key], strict=True)):
            rows.append(f"| {key}[{dim}] | {x:.4f} | {y:.4f} |")
    return "\n".join(rows)

"""The SORL paper's published OGBench success rates, to print beside a sweep's own.

Espinosa-Dice, Zhang, Chen, Guo, Oertell, Swamy, Brantley, Sun, "Scaling Offline RL via Efficient and Expressive
Shortcut Models", arXiv 2505.22866 (2025): success in %, mean over 8 seeds and over the environment's 5
single-task variants (``-singletask-task1`` ... ``task5``), offline training only, state-based observations.
Keys are this project's environment names (``conf/ogbench/<name>.yaml``, the dataset name without ``-v0``).
"""

from __future__ import annotations

__all__ = ["CITATION", "METHODS", "PUBLISHED_SUCCESS", "published_success"]

CITATION = "Espinosa-Dice et al., arXiv 2505.22866 (2025), 8 seeds, mean over 5 tasks"
METHODS = ("BC", "IQL", "ReBRAC", "IDQL", "FQL", "SORL")

#: ``{environment: {method: success %}}``, as published.
PUBLISHED_SUCCESS: dict[str, dict[str, int]] = {
    env: dict(zip(METHODS, values, strict=True))
    for env, values in {
        "antmaze-large-navigate": (11, 53, 81, 21, 79, 89),
        "antmaze-giant-navigate": (0, 4, 26, 0, 9, 9),
        "humanoidmaze-medium-navigate": (2, 33, 22, 1, 58, 64),
        "humanoidmaze-large-navigate": (1, 2, 2, 1, 4, 5),
        "antsoccer-arena-navigate": (1, 8, 0, 12, 60, 69),
        "cube-single-play": (5, 83, 91, 95, 96, 97),
        "cube-double-play": (2, 7, 12, 15, 29, 25),
        "scene-play": (5, 28, 41, 46, 56, 57),
    }.items()
}


def published_success(environment: str, method: str = "SORL") -> float | None:
    """The published success of ``method`` on ``environment`` as a fraction in [0, 1], ``None`` if not published.

    Examples:
        >>> published_success("cube-single-play")
        0.97
        >>> published_success("cube-single-play", "FQL"), published_success("pointmaze-medium-navigate")
        (0.96, None)
    """
    value = PUBLISHED_SUCCESS.get(environment, {}).get(method)
    return None if value is None else value / 100

"""Checks for offline transition data, raising ``ValueError`` that names source, key and problem.

Every loader in :mod:`torchrl_sorl.data` runs its arrays through these functions before building a
replay buffer, so a bad file fails loudly instead of producing a silently wrong dataset.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

logger = logging.getLogger(__name__)

#: Reference action bound: SORL/FQL clip dataset actions to ``[-1 + 1e-5, 1 - 1e-5]``.
ACTION_CLIP = 1.0 - 1e-5


def in_unit_box(bounds) -> bool:
    """Whether a box's ``low`` / ``high`` (a gymnasium ``Box``, or a TorchRL spec's ``space``) lie within [-1, 1]:
    OGBench's range, where data is clipped to ``ACTION_CLIP`` and FQL acts.

    >>> import gymnasium as gym
    >>> in_unit_box(gym.spaces.Box(-1, 1, (2,))), in_unit_box(gym.spaces.Box(-2, 2, (1,)))
    (True, False)
    """
    return bool((bounds.low >= -1).all()) and bool((bounds.high <= 1).all())


def check_keys(arrays: Mapping[str, object], required: list[str], *, source: str) -> None:
    """Raise if a required key is missing.

    >>> check_keys({"observations": 0}, ["observations"], source="x.npz")
    """
    missing = [k for k in required if k not in arrays]
    if missing:
        raise ValueError(
            f"{source}: missing key(s) {missing}; found {sorted(arrays)}, need {required}"
        )


def check_lengths(arrays: Mapping[str, np.ndarray], *, source: str) -> int:
    """Raise if arrays are empty, scalar, or disagree on their first (transition) dimension.

    >>> check_lengths({"a": np.zeros((3, 2)), "b": np.zeros(3)}, source="x")
    3
    """
    lengths = {}
    for key, value in arrays.items():
        if np.ndim(value) == 0:
            raise ValueError(f"{source}: key {key!r} is a scalar, expected an array of transitions")
        lengths[key] = len(value)
    if len(set(lengths.values())) > 1:
        shapes = {k: tuple(np.shape(v)) for k, v in arrays.items()}
        raise ValueError(f"{source}: mismatched lengths along dim 0: {shapes}")
    n = next(iter(lengths.values()), 0)
    if n == 0:
        raise ValueError(f"{source}: dataset is empty (0 transitions)")
    return n


def check_finite(array: np.ndarray, *, key: str, source: str) -> None:
    """Raise if a floating array holds NaN or inf, naming the first bad row.

    >>> check_finite(np.ones(3), key="actions", source="x")
    """
    if not np.issubdtype(array.dtype, np.floating):
        return
    bad = ~np.isfinite(array)
    if bad.any():
        rows = np.flatnonzero(bad.reshape(len(array), -1).any(-1))
        raise ValueError(
            f"{source}: key {key!r} (shape {tuple(array.shape)}) has {int(bad.sum())} NaN/inf "
            f"value(s), first at row {int(rows[0])}"
        )


def check_widths(found: Mapping[str, int], expected: Mapping[str, int], *, source: str, env: str) -> None:
    """Raise if a key's width (last dimension) is not the one the task's environment ``env`` has.

    >>> check_widths({"actions": 3}, {"actions": 2}, source="x.npz", env="the environment 'e'")
    Traceback (most recent call last):
    ...
    ValueError: x.npz: key 'actions' has width 3, but the environment 'e' has width 2: the file belongs to another task
    """
    for key, width in expected.items():
        if found[key] != width:
            raise ValueError(
                f"{source}: key {key!r} has width {found[key]}, but {env} has width {width}: the file "
                "belongs to another task"
            )


def check_dims(array: np.ndarray, ndim: int, *, key: str, source: str) -> None:
    """Raise if ``array`` does not have ``ndim`` dimensions.

    >>> check_dims(np.zeros((4, 2)), 2, key="actions", source="x")
    """
    if array.ndim != ndim:
        raise ValueError(
            f"{source}: key {key!r} has shape {tuple(array.shape)}, expected {ndim} dims"
        )


def clip_actions(actions: np.ndarray, *, source: str, bound: float = ACTION_CLIP) -> np.ndarray:
    """Clip actions to ``[-bound, bound]`` as the SORL reference does, logging how many were clipped.

    >>> clip_actions(np.array([[0.0, 1.0]]), source="x")
    array([[0.     , 0.99999]])
    """
    outside = np.abs(actions) > 1.0
    clipped = np.abs(actions) > bound
    n_clipped = int(clipped.sum())
    if n_clipped:
        log = logger.warning if outside.any() else logger.info
        log(
            "%s: clipped %d of %d action values to [-%s, %s] (%d were outside [-1, 1])",
            source,
            n_clipped,
            actions.size,
            bound,
            bound,
            int(outside.sum()),
        )
        actions = np.clip(actions, -bound, bound)
    return actions


def check_flags(terminated: np.ndarray, done: np.ndarray, *, source: str) -> None:
    """Raise if a terminated transition is not also done (TorchRL: ``done = terminated | truncated``).

    >>> check_flags(np.array([0, 1], bool), np.array([0, 1], bool), source="x")
    """
    bad = terminated & ~done
    if bad.any():
        raise ValueError(
            f"{source}: key 'terminated' is set where 'done' is not, at {int(bad.sum())} row(s) "
            f"(first {int(np.flatnonzero(bad)[0])})"
        )

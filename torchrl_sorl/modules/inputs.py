"""Checks at the TorchRL-module boundary: an input tensordict has the keys a module reads, widths and finite values.

Both are skipped while ``torch.compile`` traces (they would break the graph); eager calls pay one Python key
lookup per key and, for :func:`check_finite_observation`, one device sync.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["MissingKeyError", "check_finite_input", "check_finite_observation", "check_last_dim", "require_keys"]


class MissingKeyError(KeyError):
    """A ``KeyError`` whose message prints as written (``KeyError`` itself shows its message's ``repr``)."""

    def __str__(self) -> str:
        return str(self.args[0])


def require_keys(tensordict: TensorDictBase, keys: Sequence[NestedKey], *, caller: str) -> None:
    """Raise ``KeyError`` naming every key of ``keys`` that ``tensordict`` lacks (no fallback to other keys).

    Examples:
        >>> from tensordict import TensorDict
        >>> require_keys(TensorDict(observation=torch.zeros(2, 3), batch_size=[2]), ["observation"], caller="actor")
    """
    if torch.compiler.is_compiling():
        return
    present = tensordict.keys(include_nested=True)
    missing = [key for key in keys if key not in present]
    if missing:
        found = sorted(map(str, tensordict.keys(include_nested=True, leaves_only=True)))
        raise MissingKeyError(f"{caller} reads {missing}, missing from its input tensordict (found {found})")


def check_last_dim(name: str, tensor: torch.Tensor, expected: int) -> None:
    """Raise ``ValueError`` naming ``name`` (a key or an argument), its width and the ``expected`` one.

    Examples:
        >>> check_last_dim("observation", torch.zeros(2, 3), 3)
        >>> check_last_dim("observation", torch.zeros(2, 5), 3)
        Traceback (most recent call last):
        ...
        ValueError: observation has last dimension 5 (shape (2, 5)), expected 3.
    """
    if tensor.shape[-1:] != (expected,):
        got = tensor.shape[-1] if tensor.dim() else "none (a scalar)"
        raise ValueError(f"{name} has last dimension {got} (shape {tuple(tensor.shape)}), expected {expected}.")


def check_finite_input(value: torch.Tensor, name: str, fix: str) -> None:
    """Raise ``ValueError`` naming ``name`` if a policy input holds NaN or inf (every action would be NaN); ``fix``
    says what to do. Skipped while ``torch.compile`` traces (one graph).

    Examples:
        >>> check_finite_input(torch.tensor([0.0, float("inf")]), "noise", "Pass finite noise.")
        Traceback (most recent call last):
        ...
        ValueError: noise holds 1 NaN/inf value(s) of 2: the policy would return NaN actions. Pass finite noise.
    """
    if torch.compiler.is_compiling() or bool(value.isfinite().all()):
        return
    bad = int((~value.isfinite()).sum())
    raise ValueError(f"{name} holds {bad} NaN/inf value(s) of {value.numel()}: the policy would return NaN actions. "
                     f"{fix}")


def check_finite_observation(observation: torch.Tensor, key: NestedKey) -> None:
    """Raise ``ValueError`` if ``observation`` holds NaN or inf, which would make every sampled action NaN.

    Examples:
        >>> check_finite_observation(torch.zeros(2, 3), "observation")
    """
    check_finite_input(observation, f"observation {key!r}",
                       "Fix the environment or its transforms, or pass check_observations=False to skip this check.")

"""Interrupts (Ctrl-C, a scheduler's pre-emption ``sys.exit``) that surface as themselves through tensordict.

A ``KeyboardInterrupt`` or ``SystemExit`` that lands inside a ``params.to_module(module)`` block (every loss
update, the best-of-N critic ensemble) reaches the caller as a ``RuntimeError`` from tensordict; the entry
points that run a job (``SORLTrainer.train``, ``torchrl_sorl.trainer.train``, ``evaluate_checkpoint``) undo that,
so that submitit requeues a pre-empted job instead of failing it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

__all__ = ["interrupts_kept"]

_TENSORDICT_TRUTH_ERROR = "Converting a tensordict to boolean value is not permitted"


@contextlib.contextmanager
def interrupts_kept() -> Iterator[None]:
    """Let a ``KeyboardInterrupt`` or ``SystemExit`` raised inside a ``params.to_module(module)`` block through.

    tensordict's context exit returns the swapped-out parameters, which Python tests for truth when an exception
    that is not an ``Exception`` passes (a Ctrl-C, submitit's pre-emption requeue ``sys.exit``): that test raises
    "Converting a tensordict to boolean value is not permitted" in its place, after the parameters were put back.
    Here that error gives way to the original interrupt (so a pre-empted SLURM job is requeued, not failed).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> net = torch.nn.Linear(2, 2)
        >>> try:
        ...     with interrupts_kept(), TensorDict.from_module(net).detach().clone().to_module(net):
        ...         raise KeyboardInterrupt
        ... except KeyboardInterrupt:
        ...     print("interrupted")
        interrupted
    """
    try:
        yield
    except RuntimeError as error:
        interrupt = error.__context__
        if isinstance(interrupt, (KeyboardInterrupt, SystemExit)) and _TENSORDICT_TRUTH_ERROR in str(error):
            raise interrupt from None
        raise

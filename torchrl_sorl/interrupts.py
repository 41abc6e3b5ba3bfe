"""Interrupts and a scheduler's signals, as a job should meet them: never hidden, never mid-write, never lost.

- :func:`interrupts_kept`: a ``KeyboardInterrupt`` or ``SystemExit`` (a Ctrl-C, submitit's pre-emption
  ``sys.exit``) that another error replaced on its way out (tensordict's ``to_module`` exit, ``torch.save``'s zip
  writer) surfaces as itself, so that submitit requeues a pre-empted job instead of failing it.
- :func:`signals_deferred`: a checkpoint write finishes before a signal that arrives during it is acted on.
- :func:`stop_requested_by_signal`: SIGTERM (and SIGUSR1 / SIGUSR2, unless a launcher such as submitit handles
  them) and an interactive Ctrl-C stop training at the next update boundary with a last checkpoint, then exit
  with the conventional code (128 + the signal's number: 130 for Ctrl-C) and say how to resume; a second
  Ctrl-C stops at once (after a checkpoint write in progress), with one line, not a traceback.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["STOP_SIGNALS", "interrupts_kept", "signals_deferred", "stop_requested_by_signal"]

log = logging.getLogger(__name__)

#: The signals a scheduler sends before it kills a job: SLURM's and Kubernetes' SIGTERM, the SIGUSR1 / SIGUSR2
#: that launchers ask SLURM for (``--signal=USR2@90``).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2)
_HELD = (signal.SIGINT, *STOP_SIGNALS)


def _interrupt_behind(error: BaseException) -> BaseException | None:
    """The ``KeyboardInterrupt`` / ``SystemExit`` during whose handling ``error`` was raised, if any."""
    seen = set()
    context = error.__context__
    while context is not None and id(context) not in seen:
        if isinstance(context, (KeyboardInterrupt, SystemExit)):
            return context
        seen.add(id(context))
        context = context.__context__
    return None


@contextlib.contextmanager
def interrupts_kept() -> Iterator[None]:
    """Let a ``KeyboardInterrupt`` or ``SystemExit`` through that another error replaced while it passed.

    tensordict's ``to_module`` context exit tests the swapped-out parameters for truth when an interrupt passes
    ("Converting a tensordict to boolean value is not permitted"); ``torch.save`` interrupted inside its zip
    writer raises "enforce fail at inline_container.cc". Either error, raised while the interrupt was being
    handled, gives way to the interrupt (so a pre-empted SLURM job is requeued, not failed).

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
    except Exception as error:
        interrupt = _interrupt_behind(error)
        if interrupt is not None:
            raise interrupt from None
        raise


def _handlers(signals: tuple[signal.Signals, ...]) -> dict[signal.Signals, Callable | int]:
    """Each signal's Python-level handler (those set from C, ``None``, are left alone)."""
    return {s: h for s in signals if (h := signal.getsignal(s)) is not None}


@contextlib.contextmanager
def signals_deferred(signals: tuple[signal.Signals, ...] = _HELD) -> Iterator[None]:
    """Hold ``signals`` until the block ends (a checkpoint is written whole), then deliver them, in order.

    Outside the main thread, where Python cannot set handlers, the block runs as is.

    Examples:
        >>> import os
        >>> inherited = signal.signal(signal.SIGINT, signal.default_int_handler)  # a background job ignores it
        >>> try:
        ...     with signals_deferred():
        ...         os.kill(os.getpid(), signal.SIGINT)
        ...         print("the write finished")
        ... except KeyboardInterrupt:
        ...     print("then the interrupt")
        the write finished
        then the interrupt
        >>> _ = signal.signal(signal.SIGINT, inherited)
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = _handlers(signals)
    for number in previous:
        signal.signal(number, lambda received, frame: pending.append(received))
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        for number in pending:
            signal.raise_signal(number)


@contextlib.contextmanager
def stop_requested_by_signal(trainer: Any, resume: str) -> Iterator[None]:
    """Run ``trainer.train()`` inside: a stop signal ends it at the next update boundary (TorchRL's
    ``Trainer.stop_on_signal``; the trainer writes its last checkpoint), then logs "stopped at step N on SIGTERM;
    resume with <resume>" and raises ``SystemExit(128 + signal)``, the exit status a scheduler expects.

    Ctrl-C (SIGINT, when Python's own handler is installed: an interactive run, not a background job that
    ignores it) is such a signal too, exit status 130. A second one during the stop raises at once (a checkpoint
    write in progress finishes first, :func:`signals_deferred`) and ends the run with one line naming the last
    checkpoint's step and the same exit status. A signal that a launcher handles itself (submitit's SIGUSR2,
    which requeues the job) is left to it.

    Examples:
        >>> # with stop_requested_by_signal(trainer, "resume=true"):
        >>> #     trainer.train()
    """
    ours = [number for number, handler in _handlers(STOP_SIGNALS).items() if handler == signal.SIG_DFL]
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        ours.append(signal.SIGINT)
    with trainer.stop_on_signal(ours) as stop:
        try:
            yield
        except KeyboardInterrupt:
            if not stop.requested:
                raise
            log.warning("stopped at once at step %d on a second %s; resume with %s (from the last checkpoint)",
                        trainer.completed_steps, stop.signal_name, resume)
            raise SystemExit(128 + signal.Signals[stop.signal_name]) from None
    if stop.requested:
        log.warning("stopped at step %d on %s; resume with %s", trainer.completed_steps, stop.signal_name, resume)
        raise SystemExit(128 + signal.Signals[stop.signal_name])

"""What our fast paths share: room for one compiled graph per step count, candidate count and shape, and a
word when ``precision="bf16"`` will be slower than fp32 on this CPU.

A compiled function keeps at most ``torch._dynamo.config.recompile_limit`` graphs (8 by default); past that,
torch runs it eagerly with one warning. Our compiled samplers and updates legitimately need one graph per
``(M, N, batch shape)`` or per step count ``k``, shared by every instance (dynamo counts per code object), so
they raise the limit when they compile.
"""

from __future__ import annotations

import logging
from collections.abc import Hashable

import torch

__all__ = ["allow_compiled_graphs", "cpu_has_bf16_units", "say_if_bf16_is_slow", "say_once"]

_log = logging.getLogger(__name__)
_SAID: set[Hashable] = set()  # the keys say_once has logged


def say_once(log: logging.Logger, key: Hashable, message: str, *args: object) -> None:
    """``log.warning(message, *args)`` the first time this process sees ``key``: a fast path's fallback or a slow
    setting is said once, not at every call.

    Examples:
        >>> say_once(_log, ("example", 1), "said once")
        >>> ("example", 1) in _SAID
        True
    """
    if key not in _SAID:
        _SAID.add(key)
        log.warning(message, *args)


def allow_compiled_graphs(count: int) -> None:
    """Let every compiled function keep at least ``count`` graphs before torch falls back to eager.

    Examples:
        >>> allow_compiled_graphs(64)
        >>> torch._dynamo.config.recompile_limit >= 64
        True
    """
    config = torch._dynamo.config
    config.recompile_limit = max(config.recompile_limit, count)


def cpu_has_bf16_units() -> bool:
    """Whether this CPU computes bf16 in hardware (avx512_bf16 or AMX tiles), as torch reports it.

    Examples:
        >>> isinstance(cpu_has_bf16_units(), bool)
        True
    """
    checks = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(check() for check in checks if check) or not any(checks)  # a torch that cannot tell: no word


def say_if_bf16_is_slow(who: str, device: torch.device | str) -> None:
    """Log once per ``who`` (``logging.warning``) that ``precision="bf16"`` on a CPU without bf16 units runs
    emulated, several times slower than fp32 (``benchmarks/RESULTS.md``: 5x for the update on an AMD EPYC).

    Examples:
        >>> say_if_bf16_is_slow("FastPolicy", "cuda")  # says nothing off the CPU
    """
    if torch.device(device).type != "cpu" or cpu_has_bf16_units():
        return
    say_once(_log, ("bf16 is slow", who), "%s: precision='bf16' on a CPU without bf16 units (no avx512_bf16 / AMX): it runs emulated, "
                 "several times slower than fp32 (about 5x for the update in benchmarks/RESULTS.md); "
                 "precision='fp32' is faster here", who)

"""What our fast paths share: room for one compiled graph per step count, candidate count and shape, a word when
``precision="bf16"`` will be slower than fp32 on this CPU, what ``compile="auto"`` and ``precision="auto"`` decide,
and where torch.compile's caches live.

A compiled function keeps at most ``torch._dynamo.config.recompile_limit`` graphs (8 by default); past that,
torch runs it eagerly with one warning. Our compiled samplers and updates legitimately need one graph per
``(M, N, batch shape)`` or per step count ``k``, shared by every instance (dynamo counts per code object), so
they raise the limit when they compile.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Hashable
from pathlib import Path

import torch

__all__ = ["COMPILE_SPEEDUP", "COMPILE_WARMUP_S", "allow_compiled_graphs", "compile_pays", "cpu_has_bf16_units",
           "resolve_precision", "say_if_bf16_is_slow", "say_once", "use_compile_cache"]

#: What compiling the SORL update costs once: a process that compiled it cold (an empty inductor cache) took 175 s
#: more than eager at the reference sizes (AMD EPYC Zen 3, 2 threads; issue 37's measurement; 162 s again in
#: benchmarks/compile_cache.py on 2026-12-24, benchmarks/RESULTS.md).
COMPILE_WARMUP_S = 175.0
#: What it gains per update: the compiled update ran 1.11-1.36x the eager one there; ``compile="auto"`` counts on the
#: smallest.
COMPILE_SPEEDUP = 1.11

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
    return _has_bf16_units() or not any(_bf16_checks())  # a torch that cannot tell: no word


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


def compile_pays(planned_updates: int, eager_seconds: float, *, warmup_s: float = COMPILE_WARMUP_S,
                 speedup: float = COMPILE_SPEEDUP) -> tuple[bool, str]:
    """Whether compiling pays for a run of ``planned_updates`` more updates that take ``eager_seconds`` each eager:
    when the time it saves, ``planned x eager x (1 - 1 / speedup)``, exceeds the one-time ``warmup_s``; and why.

    Examples:
        >>> compile_pays(15_000, 0.025)[0], compile_pays(20_000, 0.2)[0]  # the main job; a reference-size 20k run
        (False, True)
    """
    saved = planned_updates * eager_seconds * (1 - 1 / speedup)
    verdict = "pays" if saved > warmup_s else "does not pay"
    return saved > warmup_s, (f"compiling {verdict}: {planned_updates} updates x {eager_seconds * 1e3:.1f} ms eager "
                              f"x (1 - 1/{speedup:g}) = {saved:.0f} s saved against a {warmup_s:.0f} s compile")


def _bf16_checks() -> list:
    """torch's tests for this CPU's bf16 units (avx512_bf16, AMX tiles); ``None`` where this torch has none."""
    return [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]


def _has_bf16_units() -> bool:
    """Whether torch reports bf16 units on this CPU (``False`` where it cannot tell)."""
    return any(check() for check in _bf16_checks() if check)


def resolve_precision(precision: str, device: torch.device | str, fused: bool) -> str:
    """``"auto"``: bf16 where the hardware has bf16 units (a CUDA device that supports it, a CPU with avx512_bf16 or
    AMX) and the update runs on plain tensors, else fp32, said once; any other value as given.

    Examples:
        >>> resolve_precision("fp32", "cpu", True), resolve_precision("auto", "cpu", False)
        ('fp32', 'fp32')
    """
    if precision != "auto":
        return precision
    device = torch.device(device)
    units = torch.cuda.is_bf16_supported() if device.type == "cuda" else _has_bf16_units()
    if units and fused:
        return "bf16"
    why = "the update runs through the modules (fused=false)" if units else (
        f"this {device.type.upper()} has no bf16 units" + (" (no avx512_bf16 / AMX)" if device.type == "cpu" else ""))
    say_once(_log, ("precision auto", why), "precision='auto': fp32, since %s", why)
    return "fp32"


def use_compile_cache(directory: str | Path) -> Path:
    """Keep torch.compile's caches (inductor's FX graph and AOTAutograd caches, Triton's kernels) in ``directory``,
    so that a resumed, requeued or next-seed job of the same run warms from them, on this or another machine with
    the same torch and CPU / GPU kind. Set before the first compile of the process; the folder is made by the first
    compile that writes to it, so a run that stays eager leaves none. A ``TORCHINDUCTOR_CACHE_DIR`` the user set
    wins; torch's own default (``<tmp>/torchinductor_<user>``, which importing tensordict already writes into the
    environment) does not.

    Examples:
        >>> import os, tempfile
        >>> path = use_compile_cache(os.path.join(tempfile.mkdtemp(), "compile_cache"))
        >>> os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(path)  # (a folder set earlier in this process wins)
        True
    """
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    chosen = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if chosen and os.path.abspath(chosen) == os.path.abspath(default_cache_dir()):
        chosen = None  # torch's default, written by an import: not the user's choice
    path = Path(chosen or directory).expanduser().resolve()
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(path)
    os.environ.setdefault("TRITON_CACHE_DIR", str(path / "triton"))
    say_once(_log, ("compile cache", str(path)), "torch.compile caches in %s", path)
    return path

"""What the benchmark scripts share: model-size and output arguments, device sync, machine name, the report.

``benchmarks/`` is not a package; the scripts put this folder on ``sys.path`` and import from here.
"""

from __future__ import annotations

import argparse
import inspect
import os
import platform
from collections.abc import Callable, Iterable
from pathlib import Path

import torch


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Device, reference model sizes (obs 28, action 5, 4 x 512), torch threads and the markdown output."""
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--obs-dim", type=int, default=28)
    parser.add_argument("--action-dim", type=int, default=5)
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--markdown", default=None, help="append the result table to this file")
    parser.add_argument("--parse-only", action="store_true",
                        help="check the arguments, print them and exit without building or timing anything "
                             "(benchmarks/gpu_check.sh --dry-run)")


def exit_if_parse_only(args: argparse.Namespace, calls: Iterable[tuple[Callable, dict]] = ()) -> None:
    """With ``--parse-only``: check that each ``(callable, options)`` of ``calls`` takes those keyword options
    (without calling it), print the parsed arguments and exit 0. Call it after the script's own checks."""
    if args.parse_only:
        for target, options in calls:
            inspect.signature(target).bind_partial(**options)  # TypeError for an option it does not take
        print(f"arguments parse: {vars(args)}")
        raise SystemExit(0)


def apply_threads(args: argparse.Namespace) -> torch.device:
    """Set ``--threads`` (when given) and return ``--device``."""
    if args.threads:
        torch.set_num_threads(args.threads)
    return torch.device(args.device)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def cpu_model() -> str:
    """The CPU's model name, its logical cores and which of avx2 / avx512f / avx512_bf16 / amx_bf16 it has."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    wanted = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")
    has = [f for f in wanted if f in flags]
    lacks = [f for f in wanted if f not in flags]
    return (f"{model}, {os.cpu_count()} logical cores, flags: {' '.join(has) or 'none'}"
            f"{'; lacks ' + ' '.join(lacks) if lacks else ''}")


def machine(device: torch.device) -> str:
    """The GPU's name, or the CPU's model and flags with the torch thread count."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{cpu_model()}, {torch.get_num_threads()} torch threads"


def report(lines: list[str], markdown: str | None) -> None:
    """Print the table and append it to ``markdown`` when given."""
    text = "\n".join(lines) + "\n"
    print(text)
    if markdown:
        with open(markdown, "a") as f:
            f.write("\n" + text)

"""Benchmark: batch-1 action latency of exported policies (torchrl_sorl.export) beside the eager actor.

Reference sizes (obs 28, action 5, actor and critic 4 x 512, 2 critics). Rows: ShortcutActor M=1, M=8 and
BestOfNActor M=8 with best-of-32. Columns: the eager TorchRL actor (the yardstick, its TensorDict call), FastPolicy
compiled (torch.compile, fp32), and the exported artifacts: the torch.export program (``ep.module()``), the
AOTInductor package raw and through ``load_exported``'s checks, and ONNX in onnxruntime. Each artifact call draws
its noise (torch.randn / numpy) as a deployment would. Every call is timed on its own; the median of all warm calls
of the interleaved rounds counts (robust to a busy machine); ratio = eager / the fastest artifact. Also printed: the
export / compile time of each format and each format's largest action difference to the eager actor for the same
noise.

    python benchmarks/export_latency.py --markdown benchmarks/RESULTS.md
    python benchmarks/export_latency.py --skip-compiled --calls 200 --rounds 3

Last, the floor: the hidden-layer matrix products alone (one thread and torch's), which no format avoids.
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, make_sorl_critic
from torchrl_sorl.export import export_policy, load_exported
from torchrl_sorl.modules.fast import FastPolicy

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import add_common_arguments, apply_threads, exit_if_parse_only, report  # noqa: E402  (not a package)

CASES = (("ShortcutActor M=1", 1, 1, 0.15), ("ShortcutActor M=8", 8, 1, 0.5), ("BestOfNActor M=8, N=32", 8, 32, 3.0))
#: (column, format, export_policy's threads)
EXPORTS = (("program", "program", None), ("pt2", "pt2", None), ("pt2 1t", "pt2", 1), ("onnx", "onnx", None))


def cpu_name() -> str:
    """``lscpu``'s model name and which of avx2 / avx512f / amx_tile the CPU has (from /proc/cpuinfo)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown CPU"
    model = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), "?")
    flags = set(next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), []))
    wanted = ("avx2", "avx512f", "avx512_bf16", "amx_tile")
    present = [flag for flag in wanted if flag in flags]
    absent = [flag for flag in wanted if flag not in flags]
    return f"{model} (flags: {', '.join(present) or 'none'}; absent: {', '.join(absent) or 'none'})"


def floor_lines(args) -> list[str]:
    """The matrix work no format avoids, timed alone (one thread, then torch's): a hidden x hidden linear at 1 row
    (the weights' read) and at 32 rows (best-of-32's candidates), and the 2-member critic's batched product."""
    hidden, layers, threads = args.hidden, args.layers, torch.get_num_threads()
    weight, bias = torch.randn(hidden, hidden), torch.randn(hidden)
    stacked, stacked_bias = torch.randn(2, hidden, hidden), torch.randn(2, 1, hidden)
    one, many, both = torch.randn(1, hidden), torch.randn(32, hidden), torch.randn(2, 32, hidden)

    def median_us(call, n: int = 500) -> float:
        for _ in range(20):
            call()
        times = []
        for _ in range(n):
            start = time.perf_counter_ns()
            call()
            times.append(time.perf_counter_ns() - start)
        return statistics.median(times) / 1e3

    lines = ["", f"The floor: the {layers - 1} hidden x hidden ({hidden} x {hidden}) products of each network pass, "
             "timed alone (median us); M = 8 reads the actor's three times per step, best-of-32 multiplies 32 rows "
             "per step and scores them with 2 critics once.", "",
             "| threads | linear, 1 row | its read rate | linear, 32 rows | its rate | critic bmm 2 x 32 rows | "
             "M=8 floor | M=8 N=32 floor |", "|" + "---|" * 8]
    with torch.no_grad():
        for count in sorted({1, threads}):
            torch.set_num_threads(count)
            a = median_us(lambda: torch.nn.functional.linear(one, weight, bias))
            b = median_us(lambda: torch.nn.functional.linear(many, weight, bias))
            c = median_us(lambda: torch.baddbmm(stacked_bias, both, stacked.transpose(1, 2)))
            hidden_layers = layers - 1
            lines.append(f"| {count} | {a:.1f} | {4 * hidden * hidden / a / 1e3:.0f} GB/s | {b:.1f} | "
                         f"{2 * 32 * hidden * hidden / b / 1e3:.0f} GFLOP/s | {c:.1f} | "
                         f"{8 * hidden_layers * a / 1e3:.2f} ms | {(8 * hidden_layers * b + hidden_layers * c) / 1e3:.2f} ms |")
        torch.set_num_threads(threads)
    return lines


def build(args, num_steps: int, num_samples: int):
    torch.manual_seed(0)
    sizes = (args.hidden,) * args.layers
    actor = ShortcutActor(ShortcutNet(args.obs_dim, args.action_dim, hidden_sizes=sizes), num_steps=num_steps,
                          check_observations=False)
    if num_samples == 1:
        return actor
    return BestOfNActor(actor, make_sorl_critic(args.obs_dim, args.action_dim, hidden_sizes=sizes),
                        num_samples=num_samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(parser)
    parser.add_argument("--calls", type=int, default=300, help="timed calls per path per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--skip-compiled", action="store_true", help="no FastPolicy(compile=True) column")
    args = parser.parse_args()
    device = apply_threads(args)
    if device.type != "cpu":
        parser.error("exported policies run on the CPU: --device cpu")
    exit_if_parse_only(args, [(export_policy, {"num_steps": 1, "num_samples": 1, "format": "pt2"})])
    import onnxruntime  # noqa: PLC0415  (the export extra)

    paths = ["eager", *([] if args.skip_compiled else ["compiled"]), "program", "pt2", "pt2 1t", "pt2 1t checked",
             "ort", "ort 1t"]
    artifacts = ("program", "pt2", "pt2 1t", "ort", "ort 1t")
    lines = [
        f"### {datetime.date.today()}: {cpu_name()}, torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"onnxruntime {onnxruntime.__version__}",
        "",
        f"Batch-1 action latency, ms per call (median of {args.calls} x {args.rounds} warm calls, interleaved), MLPs "
        f"{args.layers} x {args.hidden}. `eager` = the TorchRL actor (yardstick), `compiled` = FastPolicy(compile=True), "
        "`program` = torch.export program, `pt2` = AOTInductor package (raw call), `pt2 1t` = compiled with "
        "threads=1, `pt2 1t checked` = that one through load_exported's input checks, `ort` / `ort 1t` = the ONNX "
        "file in onnxruntime (default threads / 1); ratio = eager / the fastest artifact.",
        "",
        f"| policy | {' | '.join(paths)} | ratio | goal | max abs diff to eager |",
        "|" + "---|" * (len(paths) + 4),
    ]
    timings = []
    tmp = Path(tempfile.mkdtemp(prefix="export_latency_"))
    obs = torch.randn(1, args.obs_dim)
    td = TensorDict(observation=obs, batch_size=[1])
    for label, num_steps, num_samples, goal in CASES:
        policy = build(args, num_steps, num_samples)
        calls, seconds, diffs = {"eager": lambda p=policy: p(td)}, {}, []
        if not args.skip_compiled:
            fast = FastPolicy(policy, compile=True)
            start = time.perf_counter()
            fast(td)
            seconds["compiled"] = time.perf_counter() - start
            calls["compiled"] = lambda f=fast: f(td)
        shape = (1, args.action_dim) if num_samples == 1 else (num_samples, 1, args.action_dim)
        torch.manual_seed(1)
        want = policy(td.clone())["action"]
        torch.manual_seed(1)
        noise = torch.randn(shape)
        for column, fmt, threads in EXPORTS:
            path = tmp / f"{num_steps}x{num_samples}-{column.replace(' ', '')}{'.onnx' if fmt == 'onnx' else '.pt2'}"
            start = time.perf_counter()
            export_policy(policy, path, num_steps=num_steps, num_samples=num_samples, format=fmt, threads=threads)
            seconds[column] = time.perf_counter() - start
            loaded = load_exported(path)
            diffs.append(f"{column} {(loaded(obs, noise) - want).abs().max().item():.1e}")
            if fmt == "onnx":
                rng, feed = np.random.default_rng(0), obs.numpy()
                for name, count in (("ort", None), ("ort 1t", 1)):
                    session = load_exported(path, threads=count).runner
                    calls[name] = lambda s=session, o=feed, r=rng, n=shape: s.run(
                        ["action"], {"observation": o, "noise": r.standard_normal(n, dtype=np.float32)})
            else:
                calls[column] = lambda r=loaded.runner, n=shape: r(obs, torch.randn(n))
                if column == "pt2 1t":
                    calls["pt2 1t checked"] = lambda p=loaded: p(obs)
        times: dict[str, list[float]] = {name: [] for name in paths}
        with torch.no_grad():
            for call in calls.values():  # warm-up
                for _ in range(20):
                    call()
            for _ in range(args.rounds):
                for name in paths:
                    call = calls[name]
                    for _ in range(args.calls):
                        start = time.perf_counter_ns()
                        call()
                        times[name].append(time.perf_counter_ns() - start)
        median = {name: statistics.median(v) / 1e6 for name, v in times.items()}
        best = min(median[name] for name in artifacts)
        met = "met" if best <= goal else "not met"
        cells = " | ".join(f"{median[name]:.3f}" for name in paths)
        lines.append(f"| {label} | {cells} | {median['eager'] / best:.2f} | <= {goal} ms: {met} | {', '.join(diffs)} |")
        timings.append(f"| {label} | " + " | ".join(f"{seconds.get(k, float('nan')):.1f}" for k in
                                                    ("compiled", *(e[0] for e in EXPORTS))) + " |")
        print(lines[-1], flush=True)
    lines += ["", "Export (and compile) time, s: `compiled` = FastPolicy's first call; `program` = torch.export + save + "
              "check; `pt2` = the same + AOTInductor compile and package; `onnx` = torch.export + ONNX + check.", "",
              "| policy | compiled | " + " | ".join(e[0] for e in EXPORTS) + " |", "|" + "---|" * 6, *timings,
              *floor_lines(args)]
    report(lines, args.markdown)


if __name__ == "__main__":
    main()

"""Benchmark: action latency of exported policies (torchrl_sorl.export) beside the eager actor and the authors' JAX.

Reference sizes (obs 28, action 5, actor and critic 4 x 512, 2 critics). Rows: M in {1, 8} x N in {1, 8, 32}
(N = 1: ShortcutActor, else BestOfNActor) at batch 1 and 256. Columns: the eager TorchRL actor (the yardstick, its
TensorDict call), FastPolicy compiled (torch.compile, fp32), the exported artifacts (the torch.export program,
the AOTInductor package raw and through ``load_exported``'s checks, ONNX in onnxruntime) and, with
``--authors-python``, the authors' jitted ``sample_actions`` timed in the same run (scripts/authors_latency.py).
Each artifact call draws its noise (torch.randn / numpy) as a deployment would. Every call is timed on its own;
the median of all warm calls of the interleaved rounds counts (robust to a busy machine); ratio = eager / the
fastest artifact. Also printed: the export / compile time of each format and each format's largest action
difference to the eager actor for the same noise.

    python benchmarks/export_latency.py --markdown benchmarks/RESULTS.md \
        --authors-python /work/jaxvenv/bin/python --reference /work/sorl_ref
    python benchmarks/export_latency.py --skip-compiled --batches 1 --rounds 2

Last, the floor: the hidden-layer matrix products alone (one thread and torch's), which no format avoids.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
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
from common import add_common_arguments, apply_threads, exit_if_parse_only, machine, report  # noqa: E402

CASES = tuple((f"ShortcutActor M={m}" if n == 1 else f"BestOfNActor M={m}, N={n}", m, n) for n in (1, 8, 32) for m in (1, 8))
GOALS = {(1, 1): 0.15, (8, 1): 0.5, (8, 32): 3.0}  # ms at batch 1 (the deployment goals)
ROOT = Path(__file__).resolve().parents[1]
#: (column, format, export_policy's threads)
EXPORTS = (("program", "program", None), ("pt2", "pt2", None), ("pt2 1t", "pt2", 1), ("onnx", "onnx", None))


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


def authors_times(args) -> dict[str, float]:
    """The authors' jitted ``sample_actions`` per ``"M,N,batch"`` (scripts/authors_latency.py in their venv)."""
    if not args.authors_python:
        return {}
    cases = [f"{m},{n}" for _, m, n in CASES]
    command = [args.authors_python, str(ROOT / "scripts" / "authors_latency.py"), f"--reference={args.reference}",
               f"--obs-dim={args.obs_dim}", f"--action-dim={args.action_dim}", f"--hidden={args.hidden}",
               f"--layers={args.layers}", "--cases", *cases, "--batches", *map(str, args.batches),
               f"--calls={args.calls}", f"--seconds={args.seconds * args.rounds}"]
    threads = torch.get_num_threads()
    env = {**os.environ, "XLA_FLAGS": f"--xla_cpu_multi_thread_eigen={'true' if threads > 1 else 'false'} "
                                      f"intra_op_parallelism_threads={threads}"}
    out = subprocess.run(command, capture_output=True, text=True, check=True, env=env)
    return json.loads(out.stdout.splitlines()[-1])["times"]


def timed(call, calls: int, seconds: float) -> list[int]:
    """Up to ``calls`` timed calls (ns each), fewer when they would take more than about ``seconds`` (at least 3)."""
    times, start_all = [], time.perf_counter()
    while len(times) < calls and (len(times) < 3 or time.perf_counter() - start_all < seconds):
        start = time.perf_counter_ns()
        call()
        times.append(time.perf_counter_ns() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(parser)
    parser.add_argument("--calls", type=int, default=300, help="timed calls per path per round, at most")
    parser.add_argument("--seconds", type=float, default=1.0, help="per path per round, about at most")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 256])
    parser.add_argument("--skip-compiled", action="store_true", help="no FastPolicy(compile=True) column")
    parser.add_argument("--authors-python", default=None,
                        help="a Python with JAX and the authors' dependencies: adds their jitted sample_actions")
    parser.add_argument("--reference", default=None, help="with --authors-python: their checkout")
    args = parser.parse_args()
    device = apply_threads(args)
    if device.type != "cpu":
        parser.error("exported policies run on the CPU: --device cpu")
    if args.authors_python and not args.reference:
        parser.error("--authors-python needs --reference (a checkout of nico-espinosadice/SORL)")
    exit_if_parse_only(args, [(export_policy, {"num_steps": 1, "num_samples": 1, "format": "pt2"})])
    import onnxruntime  # noqa: PLC0415  (the export extra)

    theirs = authors_times(args)
    paths = ["eager", *([] if args.skip_compiled else ["compiled"]), "program", "pt2", "pt2 1t", "pt2 1t checked",
             "ort", "ort 1t"]
    artifacts = ("program", "pt2", "pt2 1t", "ort", "ort 1t")
    lines = [
        f"### {datetime.date.today()}: {machine(device)}, torch {torch.__version__}, onnxruntime "
        f"{onnxruntime.__version__}",
        "",
        f"Action latency, ms per call (median of the warm calls of {args.rounds} interleaved rounds, each path at "
        f"most {args.calls} calls or about {args.seconds} s a round), MLPs {args.layers} x {args.hidden}. `eager` = "
        "the TorchRL actor (yardstick), `compiled` = FastPolicy(compile=True), `program` = torch.export program, "
        "`pt2` = AOTInductor package (raw call), `pt2 1t` = compiled with threads=1, `pt2 1t checked` = that one "
        "through load_exported's input checks, `ort` / `ort 1t` = the ONNX file in onnxruntime (default threads / "
        "1)" + (", `authors` = the authors' jitted `sample_actions` (JAX, scripts/authors_latency.py, the same "
                "thread count)" if theirs else "") + "; ratio = eager / the fastest artifact"
        + (", vs authors = authors / the fastest artifact" if theirs else "") + ". Goals at batch 1.",
        "",
        f"| policy | batch | {' | '.join(paths)}{' | authors' if theirs else ''} | ratio"
        f"{' | vs authors' if theirs else ''} | goal | max abs diff to eager |",
        "|" + "---|" * (len(paths) + 5 + 2 * bool(theirs)),
    ]
    timings = []
    tmp = Path(tempfile.mkdtemp(prefix="export_latency_"))
    for label, num_steps, num_samples in CASES:
        policy = build(args, num_steps, num_samples)
        loaded, seconds, fast = {}, {}, None
        if not args.skip_compiled:
            fast = FastPolicy(policy, compile=True)
        for column, fmt, threads in EXPORTS:
            path = tmp / f"{num_steps}x{num_samples}-{column.replace(' ', '')}{'.onnx' if fmt == 'onnx' else '.pt2'}"
            start = time.perf_counter()
            export_policy(policy, path, num_steps=num_steps, num_samples=num_samples, format=fmt, threads=threads)
            seconds[column] = time.perf_counter() - start
            loaded[column] = path
        for batch in args.batches:
            obs = torch.randn(batch, args.obs_dim)
            td = TensorDict(observation=obs, batch_size=[batch])
            calls, diffs = {"eager": lambda p=policy, t=td: p(t)}, []
            if fast is not None:
                start = time.perf_counter()
                fast(td)  # compiles for this batch shape
                seconds.setdefault("compiled", time.perf_counter() - start)
                calls["compiled"] = lambda f=fast, t=td: f(t)
            shape = (batch, args.action_dim) if num_samples == 1 else (num_samples, batch, args.action_dim)
            torch.manual_seed(1)
            want = policy(td.clone())["action"]
            torch.manual_seed(1)
            noise = torch.randn(shape)
            for column, fmt, _ in EXPORTS:
                artifact = load_exported(loaded[column])
                diffs.append(f"{column} {(artifact(obs, noise) - want).abs().max().item():.1e}")
                if fmt == "onnx":
                    rng, feed = np.random.default_rng(0), obs.numpy()
                    for name, count in (("ort", None), ("ort 1t", 1)):
                        session = load_exported(loaded[column], threads=count).runner
                        calls[name] = lambda s=session, o=feed, r=rng, n=shape: s.run(
                            ["action"], {"observation": o, "noise": r.standard_normal(n, dtype=np.float32)})
                else:
                    calls[column] = lambda r=artifact.runner, o=obs, n=shape: r(o, torch.randn(n))
                    if column == "pt2 1t":
                        calls["pt2 1t checked"] = lambda p=artifact, o=obs: p(o)
            times: dict[str, list[int]] = {name: [] for name in paths}
            with torch.no_grad():
                for call in calls.values():  # warm-up
                    for _ in range(3):
                        call()
                for _ in range(args.rounds):
                    for name in paths:
                        times[name] += timed(calls[name], args.calls, args.seconds)
            median = {name: statistics.median(v) / 1e6 for name, v in times.items()}
            best = min(median[name] for name in artifacts)
            goal = GOALS.get((num_steps, num_samples)) if batch == 1 else None
            met = "" if goal is None else f"<= {goal} ms: {'met' if best <= goal else 'not met'}"
            jax_ms = theirs.get(f"{num_steps},{num_samples},{batch}")
            jax_cells = f" | {jax_ms:.3f}" if theirs else ""
            versus = f" | {jax_ms / best:.2f}" if theirs else ""
            cells = " | ".join(f"{median[name]:.3f}" for name in paths)
            lines.append(f"| {label} | {batch} | {cells}{jax_cells} | {median['eager'] / best:.2f}{versus} | {met} | "
                         f"{', '.join(diffs)} |")
            print(lines[-1], flush=True)
        timings.append(f"| {label} | " + " | ".join(f"{seconds.get(k, float('nan')):.1f}" for k in
                                                    ("compiled", *(e[0] for e in EXPORTS))) + " |")
    lines += ["", "Export (and compile) time, s: `compiled` = FastPolicy's first call at batch 1; `program` = "
              "torch.export + save + check; `pt2` = the same + AOTInductor compile and package; `onnx` = torch.export "
              "+ ONNX + check. One file serves every batch (the batch dimension is dynamic).", "",
              "| policy | compiled | " + " | ".join(e[0] for e in EXPORTS) + " |", "|" + "---|" * 6, *timings,
              *floor_lines(args)]
    report(lines, args.markdown)


if __name__ == "__main__":
    main()

"""Load time, peak memory and batch-256 sampling time of ``load_ogbench`` on a 1M-transition file.

The file has cube-single's shapes (observations 28, actions 5, qpos 21, qvel 20; trajectories of
1001 states) filled with random values, and is loaded as ``cube-single-play-singletask-task2-v0``
so relabelling is timed too. Each phase runs in a fresh process so its peak RSS is its own.

    python benchmarks/data_loading.py --transitions 1000000 --out /tmp/bench
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

NAME = "cube-single-play-singletask-task2-v0"


def make_file(out: Path, transitions: int, seed: int = 0) -> Path:
    """An OGBench-format file (+ -val) with ``transitions`` transitions, uncompressed."""
    traj = 1001
    n_traj = max(1, transitions // (traj - 1))
    n = n_traj * traj
    rng = np.random.default_rng(seed)
    terminals = np.zeros(n, bool)
    terminals[traj - 1 :: traj] = True
    arrays = {
        "observations": rng.normal(size=(n, 28)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(n, 5)).astype(np.float32),
        "terminals": terminals,
        "qpos": rng.normal(scale=0.1, size=(n, 21)).astype(np.float32),
        "qvel": rng.normal(size=(n, 20)).astype(np.float32),
    }
    out.mkdir(parents=True, exist_ok=True)
    path = out / "cube-single-play-v0.npz"
    np.savez(path, **arrays)
    np.savez(out / "cube-single-play-v0-val.npz", **{k: v[: traj * 2] for k, v in arrays.items()})
    return path


def phase(path: Path, cache: Path, storage: str, samples: int) -> dict[str, float]:
    """Load once (timed), then time ``samples`` batch-256 draws (best of 5 rounds)."""
    from torchrl_sorl.data import load_ogbench

    device = "cuda" if storage == "device" else None
    t0 = time.perf_counter()
    rb = load_ogbench(NAME, dataset_path=path, cache_dir=cache, storage=storage, device=device)
    load_s = time.perf_counter() - t0
    rounds = []  # best of 5 rounds: these machines are shared and noisy
    for _ in range(5):
        rb.sample()
        t0 = time.perf_counter()
        for _ in range(samples // 5):
            batch = rb.sample()
        if storage == "device":
            import torch

            torch.cuda.synchronize()
        rounds.append((time.perf_counter() - t0) / (samples // 5) * 1e3)
    sample_ms = min(rounds)
    assert batch.shape[0] == 256
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "transitions": len(rb),
        "load_s": load_s,
        "sample_ms": sample_ms,
        "peak_rss_mb": peak_mb,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--transitions", type=int, default=1_000_000)
    parser.add_argument("--out", type=Path, default=Path("/tmp/torchrl_sorl_bench"))
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--phase", help=argparse.SUPPRESS)
    args = parser.parse_args()
    path, cache = args.out / "cube-single-play-v0.npz", args.out / "cache"
    if args.phase:
        print(json.dumps(phase(path, cache, args.phase, args.samples)))
        return
    t0 = time.perf_counter()
    make_file(args.out, args.transitions)
    print(
        f"wrote {path} ({path.stat().st_size / 2**20:.0f} MiB) in {time.perf_counter() - t0:.1f} s"
    )
    subprocess.run(["rm", "-rf", str(cache)], check=True)
    import torch

    runs = [("first load (convert + cache) / memory", "memory"), ("cached / memory", "memory"),
            ("cached / memmap", "memmap")] + ([("cached / device", "device")] if torch.cuda.is_available() else [])  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    print(
        "| run | transitions | load s | batch-256 sample ms | peak RSS MiB |\n|---|---|---|---|---|"
    )
    for label, storage in runs:
        cmd = [
            sys.executable,
            __file__,
            "--out",
            str(args.out),
            "--samples",
            str(args.samples),
            "--phase",
            storage,
        ]
        r = json.loads(
            subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
        )
        print(
            f"| {label} | {r['transitions']} | {r['load_s']:.2f} | {r['sample_ms']:.3f} | {r['peak_rss_mb']:.0f} |"
        )


if __name__ == "__main__":
    main()

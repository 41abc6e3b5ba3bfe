"""Benchmark (issue 37): a compiled SORL update started cold against one warmed from the run's own compile cache.

Each attempt is a fresh process that builds the reference-size update (obs 28, action 5, 4 x 512, batch 256, as
``update_rate.py``), compiles it (``compile=True``) and times ``--updates`` updates, with the system's temporary
folder emptied first (so torch's default inductor cache, ``/tmp/torchinductor_<user>``, is gone) and
``TORCHINDUCTOR_CACHE_DIR`` at the run's cache (``use_compile_cache``, what ``compile.cache_dir`` sets). The first
attempt finds that cache empty (cold); the next ones find it filled (warm), as a resumed or next-seed job would,
and the last one reads a copy of the cache in another folder, as a requeued job whose run directory was moved
(or copied to another machine with the same torch and CPU kind) would. Printed: each attempt's wall time to the
end of its updates, and cold / warm.

    python benchmarks/compile_cache.py                   # 1 cold + 2 warm attempts, 20 updates each
    python benchmarks/compile_cache.py --hidden 128 --layers 3 --obs-dim 2 --action-dim 2   # the embedded default's sizes
"""

from __future__ import annotations

import argparse
import datetime
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_model, report  # noqa: E402  (benchmarks/ is not a package)

CHILD = """
import sys, time, torch
from tensordict import TensorDict
from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.compiling import use_compile_cache
from torchrl_sorl.trainer import SORLUpdater
from torchrl.data import Bounded
cache, obs, act, hidden, layers, updates = sys.argv[1], *map(int, sys.argv[2:])
use_compile_cache(cache)
torch.manual_seed(0)
sizes = (hidden,) * layers
actor = ShortcutActor(ShortcutNet(obs, act, hidden_sizes=sizes), spec=Bounded(-1, 1, shape=(act,)), num_steps=8)
loss = SORLLoss(actor, make_sorl_critic(obs, act, hidden_sizes=sizes)).make_value_estimator(gamma=0.99)
updater = SORLUpdater(loss, compile=True)
n = 256
batch = TensorDict({"observation": torch.randn(n, obs), "action": torch.rand(n, act) * 2 - 1,
                    ("next", "observation"): torch.randn(n, obs), ("next", "reward"): torch.randn(n, 1),
                    ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
                    ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, batch_size=[n])
for _ in range(updates):
    updater.step(batch)
"""


def attempt(cache: Path, args: argparse.Namespace) -> float:
    """One fresh process, its temporary folder empty; the seconds it took."""
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "TMPDIR": tmp, "OMP_NUM_THREADS": str(args.threads)}
        env.pop("TORCHINDUCTOR_CACHE_DIR", None)
        env.pop("TRITON_CACHE_DIR", None)
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", CHILD, str(cache), str(args.obs_dim), str(args.action_dim),
                        str(args.hidden), str(args.layers), str(args.updates)], env=env, check=True)
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--obs-dim", type=int, default=28)
    parser.add_argument("--action-dim", type=int, default=5)
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--warm", type=int, default=2, help="warm attempts after the cold one")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--markdown", default=None, help="append the result table to this file")
    args = parser.parse_args()
    import torch

    with tempfile.TemporaryDirectory() as run:
        cache, moved = Path(run) / "compile_cache", Path(run) / "moved" / "compile_cache"
        cold = attempt(cache, args)
        warm = [attempt(cache, args) for _ in range(args.warm)]
        shutil.copytree(cache, moved)
        warm_moved = attempt(moved, args)
    lines = [f"### {datetime.date.today()} on {cpu_model()}, {args.threads} threads (torch {torch.__version__})", "",
             f"A fresh process compiles the update (obs {args.obs_dim}, action {args.action_dim}, {args.layers} x "
             f"{args.hidden}, batch 256, `compile=True`) and runs {args.updates} updates, its temporary folder empty "
             "(torch's default inductor cache gone); wall time of the whole process.", "",
             "| attempt | run's compile cache | s |", "|---|---|---|",
             f"| cold | empty | {cold:.1f} |"]
    lines += [f"| warm {i + 1} | filled by the cold attempt | {w:.1f} |" for i, w in enumerate(warm)]
    lines += [f"| warm, moved | a copy in another folder | {warm_moved:.1f} |", "",
              f"cold / warm (median of the warm attempts): {cold / statistics.median(warm):.2f}x; "
              f"cold / moved: {cold / warm_moved:.2f}x."]
    report(lines, args.markdown)


if __name__ == "__main__":
    main()

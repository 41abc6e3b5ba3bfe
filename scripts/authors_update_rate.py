"""Time the authors' jitted ``SORLAgent.update`` (JAX, CPU) for benchmarks/update_rate.py (not part of the package).

Runs in the scratch environment of ``scripts/authors_reference_run.py`` (JAX, Flax, optax, ml_collections, a
checkout of github.com/nico-espinosadice/SORL; none of their code is copied here). It builds their agent with
their defaults at the benchmark's sizes, compiles its update on a random batch, then serves timing rounds so that
``benchmarks/update_rate.py --authors-python ...`` interleaves them with its own rows in one run: each line read
on stdin is a number of updates ``n``; it runs ``n`` updates (blocking on the result) and writes the updates per
second as one JSON line. An empty line or end of input stops it::

    echo 10 | /work/jaxvenv/bin/python scripts/authors_update_rate.py --reference /work/sorl_ref

Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from authors_latency import add_agent_arguments, make_agent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_agent_arguments(parser)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--warmup", type=int, default=40, help="updates before the first round (compiling included)")
    args = parser.parse_args()
    import jax

    rng = np.random.default_rng(0)
    n = args.batch
    batch = dict(observations=rng.standard_normal((n, args.obs_dim)).astype(np.float32),
                 actions=rng.uniform(-1, 1, (n, args.action_dim)).astype(np.float32),
                 rewards=(-rng.uniform(0, 1, n)).astype(np.float32),
                 masks=np.ones(n, np.float32),
                 next_observations=rng.standard_normal((n, args.obs_dim)).astype(np.float32))
    batch = jax.device_put(batch)
    agent = make_agent(args, batch["observations"], batch["actions"], batch_size=args.batch)
    start = time.perf_counter()
    for _ in range(args.warmup):
        agent, info = agent.update(batch)
    jax.block_until_ready(info)
    print(json.dumps({"jax": jax.__version__, "warmup_s": time.perf_counter() - start}), flush=True)
    for line in sys.stdin:
        if not line.strip():
            break
        updates = int(line)
        start = time.perf_counter()
        for _ in range(updates):
            agent, info = agent.update(batch)
        jax.block_until_ready((agent.network.params, info))
        print(json.dumps({"updates_per_s": updates / (time.perf_counter() - start)}), flush=True)


if __name__ == "__main__":
    main()

"""Time the authors' jitted ``sample_actions`` (JAX, CPU) for benchmarks/export_latency.py (not part of the package).

Runs in the scratch environment of ``scripts/authors_reference_run.py`` (JAX, Flax, optax, ml_collections, a
checkout of github.com/nico-espinosadice/SORL); none of their code is copied here. It builds their SORL agent at
the given sizes with Flax's initial weights (latency does not depend on training), jits ``sample_actions`` for each
(M, N) and batch and prints one JSON object: ``{"M,N,batch": median ms}`` over ``--calls`` warm calls, each call
ending in ``block_until_ready``. Their batched best-of-N pairs observations with the wrong candidates when a call
holds more than one observation (see authors_reference_run.py); it does the same arithmetic, so it is timed as
it is. SORL: Espinosa-Dice et al., arXiv 2505.22866.

    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false /work/jaxvenv/bin/python scripts/authors_latency.py \\
        --reference /work/sorl_ref --cases 1,1 8,1 8,32 --batches 1 256
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path


def add_agent_arguments(parser: argparse.ArgumentParser) -> None:
    """``--reference`` (their checkout) and the networks' sizes, reference sizes by default (also
    ``scripts/authors_update_rate.py``'s)."""
    parser.add_argument("--reference", type=Path, required=True, help="checkout of nico-espinosadice/SORL")
    parser.add_argument("--obs-dim", type=int, default=28)
    parser.add_argument("--action-dim", type=int, default=5)
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--layers", type=int, default=4)


def make_agent(args: argparse.Namespace, observations, actions, **settings):
    """The authors' ``SORLAgent`` with their defaults at ``args``' sizes (and ``settings``), from example rows."""
    sys.path.insert(0, str(args.reference.resolve()))
    from agents.sorl import SORLAgent, get_config

    config = get_config()
    config.update(dict(actor_layer_size=args.hidden, actor_num_layers=args.layers, value_layer_size=args.hidden,
                       value_num_layers=args.layers, **settings))
    return SORLAgent.create(0, observations, actions, dict(config))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_agent_arguments(parser)
    parser.add_argument("--cases", nargs="+", default=["1,1", "8,1", "8,32"], help="M,N pairs")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 256])
    parser.add_argument("--calls", type=int, default=300)
    parser.add_argument("--seconds", type=float, default=3.0, help="at most about this long per case")
    args = parser.parse_args(argv)

    import jax
    import numpy as np

    agent = make_agent(args, np.zeros((1, args.obs_dim), np.float32), np.zeros((1, args.action_dim), np.float32))
    result, key = {}, jax.random.PRNGKey(0)
    for case in args.cases:
        m, n = map(int, case.split(","))
        policy = jax.jit(lambda obs, k, m=m, n=n: agent.sample_actions(obs, seed=k, temperature=0,
                                                                        inference_timesteps=m, n=n))
        for batch in args.batches:
            obs = np.random.default_rng(0).standard_normal((batch, args.obs_dim)).astype(np.float32)
            for _ in range(5):  # compile and warm up
                key, sub = jax.random.split(key)
                policy(obs, sub).block_until_ready()
            times = []
            start_all = time.perf_counter()
            while len(times) < args.calls and (len(times) < 5 or time.perf_counter() - start_all < args.seconds):
                key, sub = jax.random.split(key)
                start = time.perf_counter_ns()
                policy(obs, sub).block_until_ready()
                times.append(time.perf_counter_ns() - start)
            result[f"{m},{n},{batch}"] = statistics.median(times) / 1e6
    print(json.dumps({"jax": jax.__version__, "times": result}))


if __name__ == "__main__":
    main()

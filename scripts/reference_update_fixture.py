"""Write the fixture that tests our SORL update against the authors' ``SORLAgent.update`` (run outside the project venv).

The authors' code is not part of this project: point ``--reference`` at a checkout of
github.com/nico-espinosadice/SORL and run this with a Python that has jax, flax, optax and ml_collections:

    /work/jaxvenv/bin/python scripts/reference_update_fixture.py --reference /work/sorl_ref \
        --out tests/fixtures/flax_reference_update.npz

It creates the reference agent (``agents/sorl.py``, its defaults but small networks and our lr / tau), runs
``--updates`` calls of its jitted ``update`` on random batches, and stores the parameters before and after, the
batches, each update's losses, and each update's random draws. The draws are re-derived from the agent's key
with the same ``jax.random.split`` tree the update uses (critic: step-count index and the next action's noise;
actor: consistency times and noise, flow-matching times and noise, the Q term's step-count index and noise), so
``tests/test_update_reference.py`` can hand them to our ``SORLUpdater`` and compare the two updates.
Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from reference_network_fixture import _flatten

OBS_DIM, ACTION_DIM, HIDDEN, LAYERS, BATCH = 7, 3, 32, 4, 50  # 50 = 3 x 16 + 2: the consistency ladder's remainder
SETTINGS = dict(lr=1e-3, tau=0.02, discount=0.99, grad_clip_norm=1.0, actor_layer_size=HIDDEN, value_layer_size=HIDDEN,
                actor_num_layers=LAYERS, value_num_layers=LAYERS, batch_size=BATCH)


def _draws(agent) -> dict[str, np.ndarray]:
    """The random numbers ``agent.update`` will draw, from ``agent.rng``, in the reference's split tree."""
    import jax
    import jax.numpy as jnp

    k_count, denoise = len(agent.config["k_values"]), agent.config["denoise_timesteps"]
    _, rng = jax.random.split(agent.rng)
    switch, idx_rng = jax.random.split(rng)  # critic_loss(rng)
    critic_idx = jax.random.randint(switch, (), 0, k_count)
    next_x0 = jax.random.normal(idx_rng, (BATCH, ACTION_DIM))
    _, sub = jax.random.split(rng)  # the actor's loop: rng, subrng = split(rng)
    consistency_rng, fm_rng, q_rng = jax.random.split(sub, 3)
    t_rng, x_rng = jax.random.split(consistency_rng)
    sections = int(np.log2(denoise))
    ladder = jnp.repeat(sections - 1 - jnp.arange(sections), BATCH // sections)
    ladder = jnp.concatenate([ladder, jnp.zeros(BATCH - ladder.shape[0])])
    consistency_t = jax.random.randint(t_rng, (BATCH,), 0, jnp.power(2, ladder))
    consistency_x0 = jax.random.normal(x_rng, (BATCH, ACTION_DIM))
    x_rng, t_rng = jax.random.split(fm_rng)
    flow_t = jax.random.randint(t_rng, (BATCH,), 0, denoise)
    flow_x0 = jax.random.normal(x_rng, (BATCH, ACTION_DIM))
    switch, idx_rng = jax.random.split(q_rng)
    actor_idx = jax.random.randint(switch, (), 0, k_count)
    policy_x0 = jax.random.normal(idx_rng, (BATCH, ACTION_DIM))
    out = dict(critic_k=2 ** critic_idx, next_x0=next_x0, consistency_t=consistency_t, consistency_log2_d=ladder,
               consistency_x0=consistency_x0, flow_t=flow_t, flow_x0=flow_x0, actor_k=2 ** actor_idx,
               policy_x0=policy_x0)
    return {k: np.asarray(v) for k, v in out.items()}


def _batch(rng: np.random.Generator) -> dict[str, np.ndarray]:
    eps = 1e-5  # the reference clips dataset actions to 1 - 1e-5 (envs/env_utils.py)
    return dict(observations=rng.standard_normal((BATCH, OBS_DIM)).astype(np.float32),
                actions=rng.uniform(-1 + eps, 1 - eps, (BATCH, ACTION_DIM)).astype(np.float32),
                rewards=(-rng.uniform(0, 1, BATCH)).astype(np.float32),
                masks=(rng.uniform(0, 1, BATCH) > 0.2).astype(np.float32),
                next_observations=rng.standard_normal((BATCH, OBS_DIM)).astype(np.float32))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference", type=Path, required=True, help="checkout of nico-espinosadice/SORL")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--updates", type=int, default=3)
    args = parser.parse_args()
    sys.path.insert(0, str(args.reference.resolve()))
    import jax
    from agents.sorl import SORLAgent, get_config

    config = get_config()
    config.update(SETTINGS)
    rng = np.random.default_rng(args.seed)
    example = _batch(rng)
    agent = SORLAgent.create(args.seed, example["observations"], example["actions"], dict(config))
    fixture = {f"before/{k}": v for k, v in _flatten(jax.device_get(agent.network.params)).items()}
    for u in range(args.updates):
        batch = _batch(rng)
        fixture.update({f"update{u}/batch/{k}": v for k, v in batch.items()})
        fixture.update({f"update{u}/draw/{k}": v for k, v in _draws(agent).items()})
        agent, info = agent.update(batch)
        fixture.update({f"update{u}/info/{k}": np.asarray(info[k]) for k in
                        ("critic_loss", "bc_flow_loss", "consistency_loss", "q_loss", "actor_loss")})
    fixture.update({f"after/{k}": v for k, v in _flatten(jax.device_get(agent.network.params)).items()})
    fixture["settings"] = np.array(repr(sorted(dict(config).items())))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **fixture)
    print(f"wrote {args.out}: jax {jax.__version__}; {args.updates} updates; "
          f"step counts critic {[int(fixture[f'update{u}/draw/critic_k']) for u in range(args.updates)]}, "
          f"actor {[int(fixture[f'update{u}/draw/actor_k']) for u in range(args.updates)]}")


if __name__ == "__main__":
    main()

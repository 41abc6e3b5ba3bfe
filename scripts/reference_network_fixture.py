"""Write the fixture that tests our networks against the authors' Flax networks (run outside the project venv).

The authors' code is not part of this project: point ``--reference`` at a checkout of
github.com/nico-espinosadice/SORL and run this with a Python that has jax, flax and distrax, e.g.

    python -m venv /tmp/jaxvenv && /tmp/jaxvenv/bin/pip install jax flax optax distrax ml_collections
    /tmp/jaxvenv/bin/python scripts/reference_network_fixture.py --reference /tmp/SORL \
        --out tests/modules/data/flax_reference_networks.npz

It initialises the reference's ``ShortcutModel`` (actor) and ``Value`` (2-member critic ensemble) with Flax's
own initialisers, evaluates them on random inputs, and stores weights, inputs and outputs in one ``.npz``;
``tests/modules/test_reference_networks.py`` loads the weights into ``ShortcutNet`` / ``make_sorl_critic`` and
compares the outputs. Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

OBS_DIM, ACTION_DIM, HIDDEN, BATCH, ENSEMBLE = 7, 3, (64, 64, 64, 64), 32, 2


def _flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    flat = {}
    for name, value in tree.items():
        key = f"{prefix}{name}"
        if isinstance(value, dict) or hasattr(value, "items"):
            flat.update(_flatten(dict(value), key + "/"))
        else:
            flat[key] = np.asarray(value)
    return flat


def _perturbed(params, rng: np.random.Generator):
    """Flax's initial weights, with every zero bias and unit LayerNorm scale moved off its initial value, so
    that a wrongly mapped bias or scale fails the comparison."""
    import jax

    def move(path, leaf):
        name = str(path[-1].key)
        if name in ("bias", "scale"):
            return leaf + rng.normal(0.0, 0.3, leaf.shape).astype(np.float32)
        return leaf

    return jax.tree_util.tree_map_with_path(move, params)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference", type=Path, required=True, help="checkout of nico-espinosadice/SORL")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sys.path.insert(0, str(args.reference))
    import jax
    import jax.numpy as jnp
    from utils.networks import ShortcutModel, Value

    rng = np.random.default_rng(args.seed)
    obs = rng.standard_normal((BATCH, OBS_DIM)).astype(np.float32)
    x = rng.standard_normal((BATCH, ACTION_DIM)).astype(np.float32)
    t = rng.integers(0, 8, (BATCH, 1)).astype(np.float32) / 8
    log2_steps = rng.integers(0, 4, (BATCH, 1)).astype(np.int32)  # the reference passes int32 step sizes
    action = rng.uniform(-1, 1, (BATCH, ACTION_DIM)).astype(np.float32)
    num_steps = (2.0 ** rng.integers(0, 4, (BATCH, 1))).astype(np.float32)

    actor = ShortcutModel(hidden_dims=HIDDEN, action_dim=ACTION_DIM, layer_norm=False)
    critic = Value(hidden_dims=HIDDEN, layer_norm=True, num_ensembles=ENSEMBLE)
    actor_key, critic_key = jax.random.split(jax.random.PRNGKey(args.seed))
    actor_params = _perturbed(actor.init(actor_key, obs, x, t, log2_steps)["params"], rng)
    critic_params = _perturbed(critic.init(critic_key, obs, action, num_steps)["params"], rng)
    velocity = actor.apply({"params": actor_params}, obs, x, t, log2_steps)
    q = critic.apply({"params": critic_params}, obs, jnp.asarray(action), jnp.asarray(num_steps))

    fixture = {f"actor/{k}": v for k, v in _flatten(actor_params).items()}
    fixture.update({f"critic/{k}": v for k, v in _flatten(critic_params).items()})
    fixture.update(obs=obs, x=x, t=t, log2_steps=log2_steps.astype(np.float32), action=action,
                   num_steps=num_steps, velocity=np.asarray(velocity), q=np.asarray(q))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **fixture)
    print(f"wrote {args.out}: jax {jax.__version__}; keys {sorted(fixture)}")


if __name__ == "__main__":
    main()

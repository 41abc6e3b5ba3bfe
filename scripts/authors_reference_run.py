"""Train and evaluate the authors' JAX SORL on a dataset of ours, for side-by-side studies (not part of the package).

Runs in a scratch environment with JAX, Flax, optax, distrax, ml_collections and ogbench, against a checkout of
the authors' repository (github.com/nico-espinosadice/SORL); none of their code is copied here. It imports their
agent, dataset and evaluation code and replaces only what their ``main.py`` ties to the network: OGBench reads the
dataset from ``--dataset-dir`` (the files ``examples/sorl/train.py`` generates) instead of ``~/.ogbench``, and
wandb is not used. Evaluation runs their ``agent.sample_actions`` one observation per call, as their
``utils/evaluation.py`` does, but vmapped over ``--episodes`` environments stepped in lockstep (each episode its
own key; their evaluation runs the episodes one after the other, about 50x slower here). Their batched
best-of-N pairs observations with the wrong candidates when a call holds more than one observation
(``jnp.repeat`` of the observations against a candidate-major reshape of the actions), so one observation per
call is also what keeps it correct. Success rates go to a CSV with the columns of our ``scaling.csv``::

    /work/jaxvenv/bin/python scripts/authors_reference_run.py --reference /tmp/sorl_ref \\
        --dataset-dir data_cache/generated/pointmaze-medium-navigate-v0-300ep-defaultsteps-seed0 \\
        --seed 2 --out runs/authors/seed2.csv

With ``--checkpoint FILE`` the run resumes from FILE when it exists and rewrites it every ``--checkpoint-every``
updates (their whole agent with its optimiser state and key, and numpy's sampling RNG; a file written for other
data, task, seed or settings is refused), so a killed run goes on with the very updates it would have made.

The agent's settings default to our embedded default (3 x 128 networks, lr 1e-3, tau 0.02, 15k updates, batch
256); every other value is the authors' ``agents/sorl.py`` default. SORL: Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import argparse
import csv
import functools
import os
import random
import sys
import time
from pathlib import Path


def _load_reference(reference: Path, dataset_dir: Path):
    sys.path.insert(0, str(reference.resolve()))
    import ogbench
    from envs import env_utils

    env_utils.ogbench.make_env_and_datasets = functools.partial(ogbench.make_env_and_datasets,
                                                                 dataset_dir=str(dataset_dir.resolve()))
    from agents import agents
    from agents.sorl import get_config
    from utils.datasets import Dataset, ReplayBuffer
    return env_utils.make_env_and_datasets, agents, get_config, Dataset, ReplayBuffer


def _success_rate(agent, make_env, num_episodes: int, num_steps: int, num_samples: int, seed: int) -> float:
    """Run ``num_episodes`` episodes in lockstep; each action is the authors' one-observation sample_actions."""
    import jax
    import numpy as np

    envs = [make_env() for _ in range(num_episodes)]
    observations = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
    policy = jax.jit(jax.vmap(lambda obs, key: agent.sample_actions(
        obs, seed=key, temperature=0, inference_timesteps=num_steps, n=num_samples)))
    running, success = np.ones(num_episodes, bool), np.zeros(num_episodes)
    key = jax.random.PRNGKey(seed)
    while running.any():
        key, sub = jax.random.split(key)
        actions = np.clip(np.asarray(policy(observations, jax.random.split(sub, num_episodes))), -1, 1)
        for i in np.flatnonzero(running):
            observations[i], _, terminated, truncated, info = envs[i].step(actions[i])
            if terminated or truncated:
                running[i], success[i] = False, float(info["success"])
    return float(success.mean())


def _with_params(agent, path: Path):
    """The agent with every parameter replaced by the array of the same '/'-joined path in ``path`` (.npz)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    with np.load(path) as flat:
        arrays = dict(flat)

    def replace(key_path, leaf):
        name = "/".join(str(getattr(k, "key", k)) for k in key_path)
        if name not in arrays or arrays[name].shape != leaf.shape:
            raise ValueError(f"{path}: {name} {'missing' if name not in arrays else arrays[name].shape}, the agent's "
                             f"is {leaf.shape}")
        return jnp.asarray(arrays.pop(name), dtype=leaf.dtype)

    params = jax.tree_util.tree_map_with_path(replace, agent.network.params)
    if arrays:
        raise ValueError(f"{path}: parameters the agent does not have: {sorted(arrays)}")
    return agent.replace(network=agent.network.replace(params=params))


def _identity(args: argparse.Namespace, config: dict) -> str:
    """What a checkpoint must match to be resumed: the data, task, seed and every agent setting."""
    return repr([str(args.dataset_dir.resolve()), args.env_name, args.seed, sorted(config.items())])


def _save(agent, step: int, args: argparse.Namespace, config: dict) -> None:
    """Write ``args.checkpoint`` whole or not at all (a temporary file renamed over it)."""
    import pickle

    import flax
    import numpy as np

    state = {"identity": _identity(args, config), "step": step, "agent": flax.serialization.to_bytes(agent),
             "numpy_rng": np.random.get_state(), "python_rng": random.getstate()}  # noqa: NPY002
    args.checkpoint.parent.mkdir(parents=True, exist_ok=True)
    partial = args.checkpoint.with_name(args.checkpoint.name + ".partial")
    with partial.open("wb") as file:
        pickle.dump(state, file)
        file.flush()
        os.fsync(file.fileno())
    partial.replace(args.checkpoint)


def _resume(agent, args: argparse.Namespace, config: dict):
    """``(agent, step)`` from ``args.checkpoint`` when it exists (refused if it was written for another run), else
    ``(agent, 0)``."""
    import pickle

    import flax
    import numpy as np

    if not args.checkpoint.is_file():
        return agent, 0
    with args.checkpoint.open("rb") as file:
        state = pickle.load(file)  # noqa: S301 - our own file, written by _save
    if state["identity"] != _identity(args, config):
        raise SystemExit(f"--checkpoint {args.checkpoint} was written by another run (data, task, seed or "
                         f"settings differ): move it away or name another file")
    np.random.set_state(state["numpy_rng"])  # noqa: NPY002
    random.setstate(state["python_rng"])
    print(f"resumed from {args.checkpoint} at step {state['step']}", flush=True)
    return flax.serialization.from_bytes(agent, state["agent"]), state["step"]


def _settings(config, pairs: list[str]) -> dict:
    """``KEY=VALUE`` pairs as config values of the type the key already has; an unknown key is refused."""
    values = {}
    for pair in pairs:
        key, _, text = pair.partition("=")
        if key not in config:
            raise SystemExit(f"--set {pair}: their config has no {key!r} (it has {sorted(config)})")
        kind = type(config[key])
        values[key] = text.lower() == "true" if kind is bool else kind(text)
    return values


def _evaluate(agent, make_eval_env, args: argparse.Namespace, out: Path) -> None:
    """The M x N grid of ``args`` on ``args.episodes`` episodes per cell, written cell by cell to a partial file
    that becomes ``out`` once the grid is whole (a killed run leaves no ``out`` that looks finished)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")
    with partial.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["num_steps", "num_samples", "success_rate", "episodes"])
        for m in args.num_steps:
            for n in args.num_samples:
                rate = _success_rate(agent, make_eval_env, args.episodes, m, n, seed=1000 * args.seed)
                writer.writerow([m, n, rate, args.episodes])
                file.flush()
                print(f"{out.name}: M={m} N={n}: success {rate:.2f}", flush=True)
    partial.replace(out)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference", type=Path, required=True, help="checkout of nico-espinosadice/SORL")
    parser.add_argument("--dataset-dir", type=Path, required=True, help="folder with <dataset>.npz and -val.npz")
    parser.add_argument("--env-name", default="pointmaze-medium-navigate-singletask-task3-v0")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=15_000)
    parser.add_argument("--hidden", type=int, nargs=2, default=[128, 3], metavar=("WIDTH", "LAYERS"))
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--tau", type=float, default=0.02)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="one of their agents/sorl.py config values (after --hidden/--lr/--tau), cast to that "
                             "value's type; examples/sorl/study.py's authors_settings maps one of our runs to these")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--num-steps", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    parser.add_argument("--num-samples", type=int, nargs="+", default=[1, 4, 8, 16])
    parser.add_argument("--out", type=Path, required=True,
                        help="the CSV; with several --eval-at steps a path holding '{step}'")
    parser.add_argument("--eval-at", type=int, nargs="+", default=None, metavar="STEP",
                        help="evaluate at these update counts of one run (default: --steps only)")
    parser.add_argument("--params", type=Path, default=None,
                        help="no training: act with these parameters (a --save-params file, or one of ours through "
                             "scripts/transplant.py ours-as-flax), the cross-evaluation")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="resume from this file when it exists, and write it every --checkpoint-every updates "
                             "(their whole agent, optimiser state and key included, and numpy's sampling RNG): a "
                             "killed run goes on where it was, and the same updates follow as without the break")
    parser.add_argument("--checkpoint-every", type=int, default=5000)
    parser.add_argument("--save-params", type=Path, default=None,
                        help="also write the trained agent's parameters here (.npz, '/'-joined Flax paths), for "
                             "the cross-evaluation that moves them into our BestOfNActor")
    args = parser.parse_args(argv)
    eval_at = sorted(set(args.eval_at or [args.steps]))
    if eval_at[0] < 1 or eval_at[-1] != args.steps:
        parser.error(f"--eval-at {eval_at}: each step must be in [1, --steps={args.steps}], the last = --steps")
    if len(eval_at) > 1 and "{step}" not in str(args.out):
        parser.error(f"--out {args.out}: several --eval-at steps need '{{step}}' in the path")

    import jax
    import numpy as np

    make_env_and_datasets, agents, get_config, Dataset, ReplayBuffer = _load_reference(
        args.reference, args.dataset_dir)
    config = get_config()
    width, layers = args.hidden
    config.update(actor_layer_size=width, actor_num_layers=layers, value_layer_size=width,
                  value_num_layers=layers, lr=args.lr, tau=args.tau)
    config.update(_settings(config, args.set))
    print(f"their config: {dict(config)}", flush=True)
    import ogbench

    _, _, train_dataset, _ = make_env_and_datasets(args.env_name)
    make_eval_env = functools.partial(ogbench.make_env_and_datasets, args.env_name, env_only=True)
    random.seed(args.seed)
    np.random.seed(args.seed)  # noqa: NPY002 - the authors' Dataset samples from numpy's global RNG
    train_dataset = ReplayBuffer.create_from_initial_dataset(dict(Dataset.create(**train_dataset)),
                                                             size=train_dataset.size + 1)
    example = train_dataset.sample(1)
    agent = agents[config["agent_name"]].create(args.seed, example["observations"], example["actions"], config)
    if args.params is not None:  # evaluate those parameters, no training
        agent, eval_at = _with_params(agent, args.params), [0]
    done, csv_at = 0, {t: Path(str(args.out).format(step=t)) for t in eval_at}
    if args.checkpoint is not None and args.params is None:
        agent, done = _resume(agent, args, dict(config))
        past = [t for t in eval_at if t < done or (t == done and csv_at[t].is_file())]
        if missing := [t for t in past if not csv_at[t].is_file()]:
            raise SystemExit(f"--checkpoint {args.checkpoint} is at step {done}, past --eval-at {missing} whose "
                             f"CSVs are not there: those evaluations cannot be made from it")
        eval_at = [t for t in eval_at if t not in past]
    start, first = time.time(), done
    for target in eval_at:
        for step in range(done + 1, target + 1):
            agent, info = agent.update(train_dataset.sample(config["batch_size"]))
            if step % 1000 == 0:
                losses = {k: float(v) for k, v in info.items() if k.endswith("loss")}
                print(f"step {step}: {(step - first) / (time.time() - start):.1f} updates/s, {losses}", flush=True)
            if args.checkpoint is not None and step % args.checkpoint_every == 0:
                _save(agent, step, args, dict(config))
        done = target
        _evaluate(agent, make_eval_env, args, csv_at[target])
    if args.save_params is not None:
        flat = {"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(leaf)
                for path, leaf in jax.tree_util.tree_flatten_with_path(agent.network.params)[0]}
        np.savez(args.save_params, **flat)
    jax.clear_caches()


if __name__ == "__main__":
    main()

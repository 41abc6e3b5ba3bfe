"""Minari datasets as TorchRL replay buffers, and Minari datasets made from any env and policy.

Reads episodes through Minari's own ``MinariDataset`` (not TorchRL's ``MinariExperienceReplay``,
which was seen writing all-zero copies of local datasets); writes through
``minari.create_dataset_from_buffers``, which, unlike ``DataCollector``, needs no jax.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import TensorDictReplayBuffer
from tqdm.auto import tqdm

from torchrl_sorl.data.arrays import StorageKind, buffer_from_tensordict, transitions_to_tensordict
from torchrl_sorl.data.cache import cache_dir_for, cache_key, cached
from torchrl_sorl.data.validation import in_unit_box

logger = logging.getLogger(__name__)

Policy = Callable[[np.ndarray], np.ndarray] | TensorDictModuleBase


def open_minari(dataset_id_or_path: str | Path, *, download: bool = False):
    """A ``MinariDataset`` from a local directory (the dataset's or its ``data/``) or a dataset id.

    An id is looked up under ``MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``) and, with
    ``download=True``, fetched from the remote hub (needs ``minari[hf]`` and a network).

    >>> open_minari("/nonexistent/dir")  # doctest: +SKIP
    """
    import minari

    path = Path(dataset_id_or_path).expanduser()
    if path.is_dir():
        data = path / "data" if (path / "data").is_dir() else path
        if not (data / "metadata.json").is_file():
            raise ValueError(f"{path}: not a Minari dataset (no metadata.json in it or in data/)")
        return minari.MinariDataset(data)
    return minari.load_dataset(str(dataset_id_or_path), download=download)


def minari_to_tensordict(dataset, *, clip: bool | None = None) -> TensorDict:
    """All episodes of a ``MinariDataset`` as TED transitions (``observations[t + 1]`` is next).

    ``clip=None`` clips actions to ``1 - 1e-5`` only when the action space lies in ``[-1, 1]``.

    >>> minari_to_tensordict(open_minari("cartpole/test-v0"))  # doctest: +SKIP
    """
    source = f"minari dataset {dataset.spec.dataset_id!r}"
    if not isinstance(dataset.action_space, gym.spaces.Box):
        raise ValueError(f"{source}: its action space is {dataset.action_space}; only Box (continuous) actions are "
                         "supported (SORL's policy samples continuous actions)")
    if dataset.total_episodes == 0:
        raise ValueError(f"{source}: dataset is empty (0 episodes)")
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("obs", "next", "act", "rew", "term", "trunc", "ep")
    }
    for episode in dataset.iterate_episodes():
        obs = episode.observations
        if not isinstance(obs, np.ndarray):
            raise ValueError(
                f"{source}: episode {episode.id} has {type(obs).__name__} observations; only Box "
                "(array) observations are supported (flatten dict observations first)"
            )
        n = len(episode.actions)
        if len(obs) != n + 1:
            raise ValueError(
                f"{source}: episode {episode.id} key 'observations' has {len(obs)} rows for {n} actions, expected {n + 1}"
            )
        parts["obs"].append(obs[:-1].reshape(n, -1))
        parts["next"].append(obs[1:].reshape(n, -1))
        parts["act"].append(np.asarray(episode.actions).reshape(n, -1))
        parts["rew"].append(episode.rewards)
        parts["term"].append(episode.terminations)
        trunc = np.asarray(episode.truncations, dtype=bool).copy()
        trunc[-1] |= not episode.terminations[-1]  # an unfinished episode end is a truncation
        parts["trunc"].append(trunc)
        parts["ep"].append(np.full(n, episode.id, dtype=np.int64))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    if clip is None:
        clip = in_unit_box(dataset.action_space)  # a Box: checked above
        if not clip:
            logger.warning(
                "%s: action space %s is not within [-1, 1]; actions are left unclipped (an actor whose "
                "spec is this space maps its bounds onto the model's [-1, 1])",
                source,
                dataset.action_space,
            )
    return transitions_to_tensordict(
        cat["obs"], cat["act"], cat["rew"], cat["next"], cat["term"],
        truncated=cat["trunc"], episode=cat["ep"], clip=clip, source=source,
    )  # fmt: skip


def load_minari(
    dataset_id_or_path: str | Path,
    *,
    storage: StorageKind = "memory",
    device: torch.device | str | None = None,
    batch_size: int = 256,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    download: bool = False,
    clip: bool | None = None,
) -> TensorDictReplayBuffer:
    """Load a Minari dataset (by id or by path) as a ``TensorDictReplayBuffer`` of TED transitions.

    ``clip``: see :func:`minari_to_tensordict`. The converted data is cached (memmap) in ``cache_dir``.

    >>> rb = load_minari("mujoco/hopper/expert-v0", download=True)  # doctest: +SKIP
    >>> rb.sample()["next", "reward"].shape  # doctest: +SKIP
    torch.Size([256, 1])
    """
    dataset = open_minari(dataset_id_or_path, download=download)
    dataset_id = dataset.spec.dataset_id
    if use_cache:
        metadata = Path(dataset.spec.data_path) / "metadata.json"
        key = cache_key(metadata, total_steps=dataset.total_steps, clip=clip)
        td = cached(
            lambda: minari_to_tensordict(dataset, clip=clip),
            directory=cache_dir_for("minari", cache_dir),
            name=dataset_id.replace("/", "_"),
            key=key,
        )
    else:
        td = minari_to_tensordict(dataset, clip=clip)
    logger.info("minari %s: %d transitions", dataset_id, td.shape[0])
    return buffer_from_tensordict(td, storage=storage, device=device, batch_size=batch_size)


def _numpy_policy(policy: Policy) -> Callable[[np.ndarray], np.ndarray]:
    if not isinstance(policy, TensorDictModuleBase):
        return lambda obs: np.asarray(policy(obs))
    param = next(policy.parameters(), None)
    device = param.device if param is not None else torch.device("cpu")

    def act(obs: np.ndarray) -> np.ndarray:
        td = TensorDict({"observation": torch.as_tensor(obs, dtype=torch.float32, device=device)})
        with torch.no_grad():
            return policy(td)["action"].cpu().numpy()

    return act


def make_minari_dataset(
    env: str | gym.Env,
    policy: Policy,
    num_episodes: int,
    dataset_id: str,
    *,
    seed: int | None = None,
    max_episode_steps: int | None = None,
    progress: bool = True,
    **metadata: object,
):
    """Roll out ``policy`` in ``env`` for ``num_episodes`` and save a Minari dataset ``dataset_id``.

    ``policy`` maps an observation array to an action array, or is a TorchRL actor reading
    ``"observation"`` and writing ``"action"``. ``metadata`` goes to
    ``minari.create_dataset_from_buffers`` (``algorithm_name``, ``author``, ``description``, ...;
    Minari warns about each one left out); ``eval_env`` defaults to ``env``.
    The dataset lands under ``MINARI_DATASETS_PATH``; returns the ``MinariDataset``.

    >>> ds = make_minari_dataset("CartPole-v1", lambda o: 0, 2, "cartpole/zero-v0")  # doctest: +SKIP
    >>> ds.total_episodes  # doctest: +SKIP
    2
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    if isinstance(env, str):  # the registered limit replaced, not wrapped (an inner limit would still cut episodes)
        env = gym.make(env, **({} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}))
    elif max_episode_steps is not None:
        inner = None if env.spec is None else env.spec.max_episode_steps
        if inner is not None and inner < max_episode_steps:
            raise ValueError(f"{env}: max_episode_steps={max_episode_steps} is above the env's own time limit "
                             f"({inner}), which would still cut every episode at {inner} while the dataset records "
                             f"{max_episode_steps}; make the env with gym.make(..., max_episode_steps="
                             f"{max_episode_steps}), or pass its id")
        env = gym.wrappers.TimeLimit(env, max_episode_steps)
    if max_episode_steps is None and (env.spec is None or env.spec.max_episode_steps is None):
        raise ValueError(f"{env}: has no time limit; pass max_episode_steps=")
    act = _numpy_policy(policy)
    buffers = []
    for i in tqdm(range(num_episodes), desc=dataset_id, unit="episode", disable=not progress):
        episode_seed = None if seed is None else seed + i
        obs, _ = env.reset(seed=episode_seed)
        steps: dict[str, list] = {"observations": [obs], "actions": [], "rewards": [],
                                  "terminations": [], "truncations": []}  # fmt: skip
        done = False
        while not done:
            action = act(obs)
            obs, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(steps, (obs, action, reward, terminated, truncated), strict=True):
                steps[key].append(value)
            done = terminated or truncated
        buffers.append(
            EpisodeBuffer(id=i, seed=episode_seed, **{k: np.asarray(v) for k, v in steps.items()})
        )
    metadata.setdefault("eval_env", env.spec)
    dataset = minari.create_dataset_from_buffers(dataset_id, buffers, env=env, **metadata)
    logger.info("wrote minari dataset %s (%d episodes) under %s", dataset_id, num_episodes,
                os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets"))  # fmt: skip
    return dataset

"""Plain arrays to TorchRL transitions ("TED" layout) and to a ``TensorDictReplayBuffer``.

Layout (batch dim = transitions, float32 except flags and indices)::

    observation, action, episode,
    ("next", "observation"), ("next", "reward") [N, 1],
    ("next", "terminated") [N, 1], ("next", "truncated") [N, 1], ("next", "done") [N, 1]

with ``done = terminated | truncated`` (TorchRL's rule) and ``terminated`` the flag the critic must
not bootstrap through (OGBench: ``1 - mask``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tensordict import MemoryMappedTensor, TensorDict
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers import ImmutableDatasetWriter

from torchrl_sorl.data.validation import (
    check_dims,
    check_finite,
    check_flags,
    check_lengths,
    clip_actions,
)

logger = logging.getLogger(__name__)

StorageKind = Literal["memory", "memmap", "device"]
ArrayLike = np.ndarray | torch.Tensor


def _to_numpy(value: ArrayLike) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _flag(value: ArrayLike | None, n: int, key: str, source: str) -> np.ndarray:
    if value is None:
        return np.zeros(n, dtype=bool)
    array = _to_numpy(value).reshape(len(value), -1)
    if array.shape[1] != 1:
        raise ValueError(
            f"{source}: key {key!r} has shape {tuple(np.shape(value))}, expected [N] or [N, 1]"
        )
    if not np.isin(array, (0, 1)).all():
        raise ValueError(f"{source}: key {key!r} must hold only 0/1 (or bool) values")
    return array[:, 0].astype(bool)


def episode_index(done: np.ndarray) -> np.ndarray:
    """Episode id of each transition, a new episode starting after every ``done``.

    >>> episode_index(np.array([False, True, False, True]))
    array([0, 0, 1, 1])
    """
    return np.concatenate([[0], np.cumsum(done[:-1], dtype=np.int64)])


def transitions_to_tensordict(
    observations: ArrayLike,
    actions: ArrayLike,
    rewards: ArrayLike | None,
    next_observations: ArrayLike,
    terminated: ArrayLike | None,
    done: ArrayLike | None = None,
    truncated: ArrayLike | None = None,
    *,
    episode: ArrayLike | None = None,
    clip: bool = True,
    source: str = "arrays",
) -> TensorDict:
    """Validate transition arrays and pack them into a float32 TED ``TensorDict``.

    ``done`` defaults to ``terminated | truncated``; ``truncated`` defaults to ``done & ~terminated``;
    ``episode`` defaults to a counter that starts a new episode after each ``done``. ``rewards=None``
    (goal-conditioned data) leaves out ``("next", "reward")``.

    >>> td = transitions_to_tensordict(np.zeros((4, 3)), np.zeros((4, 2)), np.zeros(4),
    ...                                np.ones((4, 3)), np.zeros(4), done=np.array([0, 1, 0, 1]))
    >>> td["episode"].tolist(), td["next", "reward"].shape
    ([0, 0, 1, 1], torch.Size([4, 1]))
    """
    arrays = {
        "observations": _to_numpy(observations),
        "actions": _to_numpy(actions),
        "next_observations": _to_numpy(next_observations),
    }
    optional = {
        "rewards": rewards,
        "terminated": terminated,
        "done": done,
        "truncated": truncated,
        "episode": episode,
    }
    arrays.update({k: _to_numpy(v) for k, v in optional.items() if v is not None})
    n = check_lengths(arrays, source=source)
    check_dims(arrays["actions"], 2, key="actions", source=source)
    if arrays["observations"].shape != arrays["next_observations"].shape:
        raise ValueError(
            f"{source}: key 'next_observations' has shape {arrays['next_observations'].shape}, "
            f"'observations' has {arrays['observations'].shape}"
        )
    for key in ("observations", "actions", "next_observations", "rewards"):
        if key in arrays:
            check_finite(arrays[key], key=key, source=source)
    term = _flag(terminated, n, "terminated", source)
    trunc = _flag(truncated, n, "truncated", source)
    done_ = term | trunc if done is None else _flag(done, n, "done", source)
    check_flags(term, done_, source=source)
    if truncated is None:
        trunc = done_ & ~term
    elif ((term | trunc) != done_).any():
        raise ValueError(f"{source}: key 'done' differs from 'terminated | truncated'")
    action = clip_actions(arrays["actions"], source=source) if clip else arrays["actions"]
    ep = arrays["episode"].astype(np.int64) if "episode" in arrays else episode_index(done_)

    def f32(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))

    def col(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(x.reshape(n, 1).copy())

    nxt = {
        "observation": f32(arrays["next_observations"]),
        "terminated": col(term),
        "truncated": col(trunc),
        "done": col(done_),
    }
    if "rewards" in arrays:
        reward = arrays["rewards"].reshape(n, -1)
        if reward.shape[1] != 1:
            raise ValueError(
                f"{source}: key 'rewards' has shape {arrays['rewards'].shape}, expected [N] or [N, 1]"
            )
        nxt["reward"] = f32(reward)
    return TensorDict(
        {
            "observation": f32(arrays["observations"]),
            "action": f32(action),
            "episode": torch.from_numpy(ep),
            "next": TensorDict(nxt, batch_size=[n]),
        },
        batch_size=[n],
    )


def _resolve_device(storage: StorageKind, device: torch.device | str | None) -> torch.device | None:
    if storage != "device":
        if device is not None:
            raise ValueError(f"device={device!r} needs storage='device', got storage={storage!r}")
        return None
    if device is None:
        if not torch.cuda.is_available():
            raise ValueError("storage='device' without device= needs CUDA, which is not available")
        device = "cuda"
    return torch.device(device)


def buffer_from_tensordict(
    td: TensorDict,
    *,
    storage: StorageKind = "memory",
    device: torch.device | str | None = None,
    batch_size: int = 256,
    memmap_dir: str | Path | None = None,
) -> TensorDictReplayBuffer:
    """Wrap a transition ``TensorDict`` in a uniform-sampling, read-only replay buffer.

    ``storage``: ``"memory"`` (RAM), ``"device"`` (e.g. a GPU, for fast sampling) or ``"memmap"``
    (on disk; an already memory-mapped ``td`` is used in place, otherwise it is written to
    ``memmap_dir`` or a temporary location).

    >>> td = TensorDict({"observation": torch.zeros(8, 3)}, batch_size=[8])
    >>> buffer_from_tensordict(td, batch_size=4).sample()["observation"].shape
    torch.Size([4, 3])
    """
    if storage not in ("memory", "memmap", "device"):
        raise ValueError(f"storage must be 'memory', 'memmap' or 'device', got {storage!r}")
    device_ = _resolve_device(storage, device)
    on_disk = _is_memmap_backed(td)
    if storage == "memmap" and not on_disk:
        td = td.memmap(prefix=memmap_dir)
    elif storage == "device":
        td = td.to(device_)
    elif storage == "memory" and on_disk:
        td = td.clone()
    return TensorDictReplayBuffer(
        storage=TensorStorage(td, device=_device_of(td)),
        sampler=RandomSampler(),
        writer=ImmutableDatasetWriter(),
        batch_size=batch_size,
    )


def _device_of(td: TensorDict) -> torch.device:
    if td.device is not None:
        return td.device
    return next(iter(td.values(True, True))).device


def _is_memmap_backed(td: TensorDict) -> bool:
    return any(isinstance(v, MemoryMappedTensor) for v in td.values(True, True))


def replay_buffer_from_arrays(
    observations: ArrayLike,
    actions: ArrayLike,
    rewards: ArrayLike,
    next_observations: ArrayLike,
    terminated: ArrayLike,
    done: ArrayLike | None = None,
    truncated: ArrayLike | None = None,
    *,
    episode: ArrayLike | None = None,
    storage: StorageKind = "memory",
    device: torch.device | str | None = None,
    batch_size: int = 256,
    memmap_dir: str | Path | None = None,
    clip: bool = True,
) -> TensorDictReplayBuffer:
    """One call from transition arrays (numpy or torch) to a ``TensorDictReplayBuffer``.

    Actions are clipped to ``[-1 + 1e-5, 1 - 1e-5]`` unless ``clip=False`` (count logged).

    >>> rb = replay_buffer_from_arrays(np.zeros((10, 3)), np.zeros((10, 2)), np.zeros(10),
    ...                                np.zeros((10, 3)), np.zeros(10), batch_size=4)
    >>> rb.sample()["next", "reward"].shape
    torch.Size([4, 1])
    """
    td = transitions_to_tensordict(
        observations,
        actions,
        rewards,
        next_observations,
        terminated,
        done,
        truncated,
        episode=episode,
        clip=clip,
    )
    return buffer_from_tensordict(
        td, storage=storage, device=device, batch_size=batch_size, memmap_dir=memmap_dir
    )


#: The arrays a transitions file (``.npz``) holds: required, then optional.
FILE_KEYS = ("observations", "actions", "rewards", "next_observations", "terminated")
OPTIONAL_FILE_KEYS = ("truncated", "episode")


def load_arrays(path: str | Path, *, storage: StorageKind = "memory", device: torch.device | str | None = None,
                batch_size: int = 256, clip: bool = True) -> TensorDictReplayBuffer:
    """A ``.npz`` of transition arrays (``FILE_KEYS``, plus ``OPTIONAL_FILE_KEYS``) as a replay buffer,
    validated as :func:`replay_buffer_from_arrays` validates arrays. ``clip=False`` keeps actions as they are, for
    an env whose action bounds are not within [-1, 1] (the actor maps its spec's bounds onto its model space).

    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "t.npz"
    >>> np.savez(path, observations=np.zeros((4, 3)), actions=np.zeros((4, 2)), rewards=np.zeros(4),
    ...          next_observations=np.zeros((4, 3)), terminated=np.zeros(4))
    >>> len(load_arrays(path))
    4
    """
    with np.load(Path(path).expanduser()) as file:
        missing = [key for key in FILE_KEYS if key not in file.files]
        if missing:
            raise ValueError(f"{path}: no {missing} array(s) (it holds {sorted(file.files)}); a transitions file "
                             f"holds {', '.join(FILE_KEYS)} and optionally {', '.join(OPTIONAL_FILE_KEYS)}")
        arrays = {key: file[key] for key in (*FILE_KEYS, *OPTIONAL_FILE_KEYS) if key in file.files}
    return replay_buffer_from_arrays(
        arrays["observations"], arrays["actions"], arrays["rewards"], arrays["next_observations"],
        arrays["terminated"], truncated=arrays.get("truncated"), episode=arrays.get("episode"), storage=storage,
        device=device, batch_size=batch_size, clip=clip,
    )

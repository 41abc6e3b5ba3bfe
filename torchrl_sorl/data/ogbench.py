"""OGBench ``.npz`` datasets (official downloads or locally generated) as TorchRL replay buffers.

Follows ``ogbench.utils.load_dataset`` (regular, non-compact layout): each trajectory stores
consecutive states ``s0..sT`` with ``terminals = 1`` on ``sT``; transitions are ``(s_t, a_t, s_{t+1})``
for ``t < T``, so the last state of each trajectory is dropped and next observations never cross a
trajectory boundary. Single-task names (``...-singletask[-taskN]-v0``) get rewards and masks from
OGBench's own ``relabel_dataset`` (computed from the state ``s_t``, as OGBench does).
"""

from __future__ import annotations

import contextlib
import logging
import pickle
import warnings
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from torchrl_sorl.data.arrays import (
    StorageKind,
    buffer_from_tensordict,
    transitions_to_tensordict,
)
from torchrl_sorl.data.cache import cache_dir_for, cache_key, cached
from torchrl_sorl.data.validation import (
    check_dims,
    check_finite,
    check_keys,
    check_lengths,
    check_widths,
)

logger = logging.getLogger(__name__)

DEFAULT_DATASET_DIR = "~/.ogbench/data"
REQUIRED_KEYS = ["observations", "actions", "terminals"]
INFO_KEYS = ["qpos", "qvel", "button_states"]
_READ_ERRORS = (zipfile.BadZipFile, EOFError, OSError, ValueError, pickle.UnpicklingError)


@dataclass(frozen=True)
class OGBenchName:
    """A parsed OGBench name: the dataset file stem, and the single-task env (``None`` if none).

    >>> OGBenchName.parse("cube-single-play-singletask-task2-v0")
    OGBenchName(dataset='cube-single-play-v0', env='cube-single-singletask-task2-v0')
    >>> OGBenchName.parse("cube-single-play-v0").env is None
    True
    """

    dataset: str
    env: str | None

    @classmethod
    def parse(cls, name: str) -> OGBenchName:
        # Same rule as ``ogbench.make_env_and_datasets``.
        splits = name.split("-")
        if len(splits) < 3 or not splits[-1].startswith("v"):
            raise ValueError(f"not an OGBench dataset name: {name!r} (e.g. 'cube-single-play-v0')")
        if "singletask" not in splits:
            return cls(dataset=name, env=None)
        pos = splits.index("singletask")
        if pos < 2:
            raise ValueError(f"not an OGBench single-task name: {name!r}")
        return cls(
            dataset="-".join(splits[:pos] + splits[-1:]),
            env="-".join(splits[: pos - 1] + splits[pos:]),
        )


def ogbench_env_id(name: str) -> str:
    """The gymnasium id of the environment that simulates ``name``: a registered id as is, else the env of an
    OGBench dataset-style single-task name (:meth:`OGBenchName.parse`: the dataset type is dropped).

    >>> ogbench_env_id("cube-single-play-singletask-task2-v0")
    'cube-single-singletask-task2-v0'
    >>> ogbench_env_id("pointmaze-medium-singletask-task1-v0")
    'pointmaze-medium-singletask-task1-v0'
    """
    import gymnasium
    import ogbench  # noqa: F401  (registers the environments)

    if name in gymnasium.registry:
        return name
    env_id = OGBenchName.parse(name).env
    if env_id is None:
        raise ValueError(
            f"{name!r} is neither a registered gymnasium id nor an OGBench single-task name "
            "like 'cube-single-play-singletask-task2-v0'"
        )
    if env_id not in gymnasium.registry:
        raise ValueError(f"{name!r} maps to {env_id!r}, which OGBench does not register")
    return env_id


def dataset_file(
    name: str,
    *,
    dataset_dir: str | Path | None = None,
    dataset_path: str | Path | None = None,
    split: Literal["train", "val"] = "train",
) -> Path:
    """Where the file of ``name``/``split`` lives (``dataset_path`` is the train file; val is ``-val``).

    >>> dataset_file("cube-single-play-singletask-v0", dataset_dir="/d", split="val").as_posix()
    '/d/cube-single-play-v0-val.npz'
    """
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'train' or 'val', got {split!r}")
    suffix = "-val.npz" if split == "val" else ".npz"
    if dataset_path is not None:
        path = Path(dataset_path).expanduser()
        return path if split == "train" else path.with_name(path.name.replace(".npz", "-val.npz"))
    directory = Path(dataset_dir or DEFAULT_DATASET_DIR).expanduser()
    return directory / f"{OGBenchName.parse(name).dataset}{suffix}"


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read and validate an OGBench file; ``ValueError`` names the file, key and problem.

    >>> read_npz("missing.npz")
    Traceback (most recent call last):
    FileNotFoundError: OGBench dataset file not found: missing.npz
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"OGBench dataset file not found: {path}")
    source = str(path)
    with open(path, "rb") as handle:  # our handle: np.load leaks its own on a corrupt zip
        try:
            file = np.load(handle, allow_pickle=False)
        except _READ_ERRORS as err:
            raise ValueError(
                f"{source}: cannot read file, not an npz or corrupt ({err!r})"
            ) from err
        if not isinstance(file, np.lib.npyio.NpzFile):
            raise ValueError(
                f"{source}: holds a single array, expected an npz archive of named arrays"
            )
        with file:
            check_keys(set(file.files), REQUIRED_KEYS, source=source)
            data = {}
            for key in [k for k in REQUIRED_KEYS + INFO_KEYS if k in file.files]:
                try:
                    data[key] = file[key]
                except _READ_ERRORS as err:
                    if _holds_objects(file, key):
                        raise ValueError(
                            f"{source}: key {key!r} is an object array (pickled Python objects), which is "
                            "refused: unpickling can run code; save it as a numeric array"
                        ) from err
                    raise ValueError(
                        f"{source}: cannot read key {key!r}, file truncated or corrupt ({err!r})"
                    ) from err
    check_lengths(data, source=source)
    check_dims(data["observations"], 2, key="observations", source=source)
    check_dims(data["actions"], 2, key="actions", source=source)
    for key in ("observations", "actions", "qpos", "qvel"):
        if key in data:
            check_finite(data[key], key=key, source=source)
    terminals = data["terminals"]
    if terminals.ndim == 2 and terminals.shape[1] == 1:  # [N, 1] as TorchRL stores flags
        terminals = data["terminals"] = terminals[:, 0]
    check_dims(terminals, 1, key="terminals", source=source)
    if not np.isin(terminals, (0, 1)).all():
        raise ValueError(f"{source}: key 'terminals' must hold only 0/1 values")
    if not terminals[-1]:
        raise ValueError(
            f"{source}: key 'terminals' is 0 at the last row, so the last trajectory is incomplete"
        )
    return data


def _holds_objects(file: np.lib.npyio.NpzFile, key: str) -> bool:
    """Whether the member ``key`` of ``file`` is an object array, from its ``.npy`` header alone."""
    fmt = np.lib.format
    try:
        with file.zip.open(f"{key}.npy") as member:
            version = fmt.read_magic(member)
            header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            return header(member)[2].hasobject
    except _READ_ERRORS:
        return False


@contextlib.contextmanager
def quiet_ogbench() -> Iterator[None]:
    """Silence the harmless float64-bounds ``UserWarning`` that OGBench's manipulation envs raise
    each time they build their action space (reset, step).

    >>> with quiet_ogbench():
    ...     pass
    """
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=".*precision lowered by casting", category=UserWarning
        )
        yield


def make_env(env_name: str, **kwargs: object):
    """``gymnasium.make`` for an OGBench env (name registered on import of ``ogbench``).

    >>> make_env("pointmaze-medium-v0").unwrapped.maze_map.shape
    (8, 8)
    """
    import gymnasium
    import ogbench  # noqa: F401  (registers the environments)

    with quiet_ogbench():
        return gymnasium.make(env_name, **kwargs)


def task_env(env_name: str, data: dict[str, np.ndarray], *, source: str):
    """The environment of ``env_name`` (:func:`make_env`), once ``data``'s observation and action widths are
    checked to be its own (:func:`~torchrl_sorl.data.validation.check_widths`).

    >>> obs, act = np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32)
    >>> task_env("pointmaze-medium-singletask-task1-v0", {"observations": obs, "actions": act}, source="x").spec.id
    'pointmaze-medium-singletask-task1-v0'
    """
    env = make_env(env_name)
    with quiet_ogbench():  # the manipulation envs build their action space anew at each access
        widths = {"observations": env.observation_space.shape[-1], "actions": env.action_space.shape[-1]}
    check_widths({"observations": data["observations"].shape[-1], "actions": data["actions"].shape[-1]},
                 widths, source=source, env=f"the environment {env_name!r}")
    return env


def relabel(env_name: str, data: dict[str, np.ndarray], env=None) -> tuple[np.ndarray, np.ndarray]:
    """Single-task ``(rewards, masks)`` from OGBench's own ``relabel_dataset`` for state rows ``data``.

    >>> import numpy as np
    >>> qpos = np.zeros((3, 2), np.float32)
    >>> relabel("pointmaze-medium-singletask-task1-v0", {"qpos": qpos})[0].shape
    (3,)
    """
    from ogbench.relabel_utils import relabel_dataset

    needed = (
        ["qpos", "button_states"] if ("scene" in env_name or "puzzle" in env_name) else ["qpos"]
    )
    check_keys(data, needed, source=f"relabelling for {env_name}")
    env = make_env(env_name) if env is None else env
    out = {k: data[k] for k in needed}
    with quiet_ogbench():
        relabel_dataset(env_name, env, out)
    return out["rewards"], out["masks"]


def npz_to_tensordict(path: str | Path, env_name: str | None = None) -> TensorDict:
    """Convert one OGBench file to TED transitions, relabelled for ``env_name`` if given.

    >>> npz_to_tensordict("cube-single-play-v0.npz")  # doctest: +SKIP
    """
    data = read_npz(path)
    terminals = data["terminals"].astype(bool)
    ob_mask = ~terminals
    if not ob_mask.any():
        raise ValueError(f"{path}: no transitions (every trajectory has a single state)")
    next_mask = np.concatenate([[False], ob_mask[:-1]])
    traj_end = np.concatenate([terminals[1:], [True]])[ob_mask]
    rewards, terminated = None, np.zeros(int(ob_mask.sum()), dtype=bool)
    if env_name is not None:
        env = task_env(env_name, data, source=str(path))
        states = {k: v[ob_mask] for k, v in data.items() if k in INFO_KEYS}
        rewards, masks = relabel(env_name, states, env)
        terminated = masks == 0
    return transitions_to_tensordict(
        data["observations"][ob_mask],
        data["actions"][ob_mask],
        rewards,
        data["observations"][next_mask],
        terminated,
        truncated=traj_end & ~terminated,
        episode=np.concatenate([[0], np.cumsum(terminals[:-1])])[ob_mask],
        source=str(path),
    )


def load_ogbench(
    name: str,
    *,
    dataset_dir: str | Path | None = None,
    dataset_path: str | Path | None = None,
    split: Literal["train", "val"] = "train",
    storage: StorageKind = "memory",
    device: torch.device | str | None = None,
    batch_size: int = 256,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    download: bool = False,
) -> TensorDictReplayBuffer:
    """Load an OGBench dataset as a ``TensorDictReplayBuffer`` of TED transitions.

    ``name`` is a dataset (``cube-single-play-v0``: no rewards, goal-conditioned) or a single-task
    name (``cube-single-play-singletask-task2-v0``: OGBench's relabelled ``("next", "reward")`` and
    ``("next", "terminated") = 1 - mask``). The file is ``dataset_path`` (its ``-val`` sibling for
    ``split="val"``) or ``<dataset_dir>/<dataset>[-val].npz``, downloaded with OGBench's own
    downloader when ``download=True``. The converted data is cached (memmap) in ``cache_dir``.

    >>> rb = load_ogbench("cube-single-play-singletask-task2-v0")  # doctest: +SKIP
    >>> rb.sample()["next", "reward"].shape  # doctest: +SKIP
    torch.Size([256, 1])
    """
    parsed = OGBenchName.parse(name)
    path = dataset_file(name, dataset_dir=dataset_dir, dataset_path=dataset_path, split=split)
    if not path.is_file() and download:
        import ogbench

        ogbench.download_datasets([parsed.dataset], str(path.parent))
    if not path.is_file():
        raise FileNotFoundError(
            f"OGBench dataset file not found: {path} (pass dataset_dir=/dataset_path=, "
            "download=True when online, or generate it: python -m torchrl_sorl.data generate)"
        )

    def build() -> TensorDict:
        return npz_to_tensordict(path, parsed.env)

    if use_cache:
        key = cache_key(path, env=parsed.env)
        td = cached(build, directory=cache_dir_for("ogbench", cache_dir), name=path.stem, key=key)
    else:
        td = build()
    logger.info("%s (%s): %d transitions from %s", name, split, td.shape[0], path)
    return buffer_from_tensordict(td, storage=storage, device=device, batch_size=batch_size)


def register() -> bool:
    """Register ``load_dataset("ogbench:<name>")`` with TorchRL's dataset registry, if it has one.

    >>> register()
    True
    """
    with warnings.catch_warnings():
        # torchrl 0.15's own collectors (imported by its datasets) warn about their own base class.
        warnings.filterwarnings(
            "ignore", message=".*WeightUpdaterBase is deprecated", category=DeprecationWarning
        )
        try:
            from torchrl.data.datasets import register_dataset
        except ImportError:
            return False
    register_dataset("ogbench", load_ogbench, replace=True)
    return True

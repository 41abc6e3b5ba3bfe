"""Safe, atomic training checkpoints: full state, every RNG, and refusal to resume a different run.

A checkpoint is a plain nested ``dict`` of tensors, numbers, strings, lists and dicts, written with
:func:`torch.save` and read back with ``torch.load(weights_only=True)``, so loading a file can never run code.
Module and optimiser ``state_dict()``s already have this form; configs should be stored as plain dicts (e.g.
``OmegaConf.to_container(cfg, resolve=True)``) and RNG states through :func:`capture_rng_state`.
"""

from __future__ import annotations

import hashlib
import logging
import os
import random
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

__all__ = [
    "CheckpointError",
    "CheckpointMismatchError",
    "NonFiniteLossError",
    "capture_rng_state",
    "check_finite",
    "checkpoint_path",
    "dataset_fingerprint",
    "latest_checkpoint",
    "load_checkpoint",
    "parameter_shapes",
    "restore_rng_state",
    "rotate_checkpoints",
    "save_checkpoint",
    "step_checkpoints",
]

logger = logging.getLogger(__name__)

_STEP_FILE = re.compile(r"^step_(\d+)\.pt$")
_TMP_GLOB = ".*.pt.*.tmp"


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be read safely (corrupt, truncated or not weights-only)."""


class CheckpointMismatchError(ValueError):
    """A checkpoint written by a different run (task, dataset or network shapes)."""


class NonFiniteLossError(FloatingPointError):
    """A loss term became NaN or infinite; raised before the state is checkpointed."""


def check_finite(values: Mapping[str, torch.Tensor], *, step: int) -> None:
    """Raise :class:`NonFiniteLossError` naming each non-finite term and the step.

    Call it on the loss terms before the optimiser step and before saving, so the last checkpoint stays the last
    good state. One fused check (a single device sync) when everything is finite.

    >>> check_finite({"loss_actor": torch.tensor(1.0)}, step=3)
    >>> check_finite({"loss_actor": torch.tensor(float("nan"))}, step=3)
    Traceback (most recent call last):
    ...
    torchrl_sorl.checkpoint.NonFiniteLossError: non-finite loss at step 3: loss_actor=nan
    """
    if not values:
        return
    tensors = {key: value.detach() for key, value in values.items()}
    if bool(torch.stack([t.float().isfinite().all() for t in tensors.values()]).all()):
        return
    bad = [
        f"{key}={t.float().mean().item():g}"
        for key, t in tensors.items()
        if not t.float().isfinite().all()
    ]
    raise NonFiniteLossError(f"non-finite loss at step {step}: {', '.join(bad)}")


def _fsync_dir(directory: Path) -> None:
    """Persist a rename (POSIX); a no-op where directories cannot be opened (Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> Path:
    """Atomically write ``state`` to ``path``: a temp file in the same directory, fsync, then ``os.replace``.

    A crash at any point leaves either the previous file or the new one, never a partial one. The temp file is
    read back with ``weights_only=True`` before it replaces ``path``, so a state that could not be loaded safely
    (an arbitrary Python object) is refused here rather than at resume time.

    >>> import tempfile, torch
    >>> d = tempfile.mkdtemp()
    >>> p = save_checkpoint(f"{d}/step_0000000010.pt", {"step": 10, "w": torch.zeros(2)})
    >>> load_checkpoint(p)["step"]
    10
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as file:
            torch.save(dict(state), file)
            file.flush()
            os.fsync(file.fileno())
        _safe_load(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    logger.info("saved checkpoint %s", path)
    return path


def _safe_load(path: Path, map_location: torch.device | str | None = "cpu") -> dict[str, Any]:
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    # torch raises UnpicklingError, RuntimeError or EOFError, depending on the damage
    except Exception as err:
        raise CheckpointError(
            f"cannot load {path} safely (weights_only=True): it is truncated, corrupt, or holds objects "
            f"other than tensors and plain containers ({type(err).__name__}: {err})"
        ) from err
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} holds a {type(state).__name__}, expected a dict checkpoint")
    return state


def _mismatches(expected: Any, found: Any, field: str) -> list[str]:
    if isinstance(expected, Mapping) and isinstance(found, Mapping):
        out = []
        for key in expected.keys() | found.keys():
            sub = f"{field}.{key}" if field else str(key)
            if key not in found:
                out.append(f"{sub} is missing from the checkpoint (current run: {expected[key]!r})")
            elif key not in expected:
                out.append(
                    f"{sub} is in the checkpoint ({found[key]!r}) but not in the current run"
                )
            else:
                out.extend(_mismatches(expected[key], found[key], sub))
        return sorted(out)
    if isinstance(expected, torch.Tensor) or isinstance(found, torch.Tensor):
        same = torch.equal(torch.as_tensor(expected), torch.as_tensor(found))
    else:
        same = expected == found
    if same:
        return []
    return [f"{field} is {found!r} in the checkpoint but {expected!r} in the current run"]


def load_checkpoint(
    path: str | os.PathLike,
    *,
    expected: Mapping[str, Any] | None = None,
    map_location: torch.device | str | None = "cpu",
) -> dict[str, Any]:
    """Load a checkpoint with ``torch.load(weights_only=True)`` and check it belongs to the current run.

    Every entry of ``expected`` (e.g. ``{"task": ..., "dataset_fingerprint": ..., "parameter_shapes": ...}``)
    must equal the checkpoint's entry of the same name, nested dicts compared field by field; otherwise a
    :class:`CheckpointMismatchError` names each differing field with both values.

    >>> import tempfile
    >>> p = save_checkpoint(f"{tempfile.mkdtemp()}/c.pt", {"task": "cube-single-play-singletask-task2-v0"})
    >>> load_checkpoint(p, expected={"task": "scene-play-singletask-task2-v0"})
    Traceback (most recent call last):
    ...
    torchrl_sorl.checkpoint.CheckpointMismatchError: ...
    """
    path = Path(path)
    state = _safe_load(path, map_location)
    if expected:
        verify_checkpoint(state, expected, source=path)
    return state


def verify_checkpoint(state: Mapping[str, Any], expected: Mapping[str, Any], *, source: Any = "checkpoint") -> None:
    """Raise :class:`CheckpointMismatchError` unless every entry of ``expected`` equals ``state``'s.

    >>> verify_checkpoint({"task": "a"}, {"task": "a"})
    """
    found = {key: state[key] for key in expected if key in state}
    problems = _mismatches(dict(expected), found, "")
    if problems:
        shown = "\n  ".join(problems[:10])
        more = f"\n  ... and {len(problems) - 10} more" if len(problems) > 10 else ""
        raise CheckpointMismatchError(
            f"refusing to use {source}: it was written by a different run:\n  {shown}{more}"
        )


def capture_rng_state() -> dict[str, Any]:
    """Every global RNG (python ``random``, numpy's legacy global, torch CPU and each CUDA device) as tensors.

    Explicit ``torch.Generator`` objects are not global: save their ``get_state()`` alongside.

    >>> import random
    >>> state = capture_rng_state()
    >>> a = random.random()
    >>> restore_rng_state(state)
    >>> random.random() == a
    True
    """
    version, internal, gauss_next = random.getstate()
    kind, keys, pos, has_gauss, cached_gaussian = np.random.get_state()  # noqa: NPY002 (the global one)
    state: dict[str, Any] = {
        "python": {
            "version": version,
            "state": torch.tensor(internal, dtype=torch.int64),
            "gauss_next": gauss_next,
        },
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached_gaussian),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Restore the RNGs captured by :func:`capture_rng_state` (CUDA only where both runs have it).

    >>> state = capture_rng_state()
    >>> a = torch.rand(2)
    >>> restore_rng_state(state)
    >>> torch.equal(torch.rand(2), a)
    True
    """
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"].tolist()), py["gauss_next"]))
    npy = state["numpy"]
    np.random.set_state(  # noqa: NPY002 (restoring the global RNG is the point)
        (
            npy["kind"],
            npy["keys"].numpy().astype(np.uint32),
            npy["pos"],
            npy["has_gauss"],
            npy["cached_gaussian"],
        )
    )
    torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
    elif "cuda" in state:
        logger.warning("checkpoint holds CUDA RNG states but CUDA is not available: not restored")


def _leaves(data: TensorDictBase | Mapping[str, Any]) -> list[tuple[str, torch.Tensor]]:
    if isinstance(data, TensorDictBase):
        items = [
            (".".join(key) if isinstance(key, tuple) else key, value)
            for key, value in data.items(include_nested=True, leaves_only=True)
        ]
    else:
        items = list(data.items())
    leaves = []
    for key, value in items:
        if isinstance(value, np.ndarray) and value.dtype != np.dtype("O"):
            value = torch.from_numpy(value)
        if not isinstance(value, torch.Tensor):
            raise TypeError(
                f"dataset entry {key!r} is a {type(value).__name__}, expected a tensor or array"
            )
        leaves.append((key, value))
    return sorted(leaves, key=lambda item: item[0])


def dataset_fingerprint(
    data: TensorDictBase | Mapping[str, Any], *, sample_rows: int | None = None
) -> str:
    """A SHA-256 hex digest of a dataset's keys, dtypes, shapes and values (tensors or numpy arrays alike).

    All values are hashed by default (a few tenths of a second per 100 MB). With ``sample_rows`` only that many
    evenly spaced rows of each entry are hashed, for datasets too large to read in full.

    >>> import torch
    >>> a = {"observations": torch.zeros(4, 2), "actions": torch.ones(4, 1)}
    >>> dataset_fingerprint(a) == dataset_fingerprint({k: v.numpy().copy() for k, v in a.items()})
    True
    """
    digest = hashlib.sha256()
    for key, value in _leaves(data):
        value = value.detach().cpu()
        digest.update(f"{key}|{value.dtype}|{tuple(value.shape)}|".encode())
        if sample_rows is not None and value.ndim and value.shape[0] > sample_rows:
            value = value[torch.linspace(0, value.shape[0] - 1, sample_rows).round().long()]
        digest.update(value.contiguous().reshape(-1).view(torch.uint8).numpy().data)
    return digest.hexdigest()


def parameter_shapes(modules: Mapping[str, nn.Module]) -> dict[str, list[int]]:
    """The shape of every tensor in each module's ``state_dict``, as ``{"name.key": [sizes]}``.

    >>> parameter_shapes({"actor": torch.nn.Linear(3, 2)})
    {'actor.weight': [2, 3], 'actor.bias': [2]}
    """
    return {
        f"{name}.{key}": list(value.shape)
        for name, module in modules.items()
        for key, value in module.state_dict().items()
        if isinstance(value, torch.Tensor)
    }


def checkpoint_path(directory: str | os.PathLike, step: int) -> Path:
    """The file name used for the checkpoint of a given step (sortable: zero-padded).

    >>> checkpoint_path("ckpt", 1200).name
    'step_0000001200.pt'
    """
    return Path(directory) / f"step_{step:010d}.pt"


def _step_files(directory: Path) -> list[tuple[int, Path]]:
    if not directory.is_dir():
        return []
    found = ((_STEP_FILE.match(p.name), p) for p in directory.iterdir())
    return sorted((int(match.group(1)), p) for match, p in found if match)


def step_checkpoints(directory: str | os.PathLike) -> list[Path]:
    """The step checkpoints in ``directory``, lowest step first (temp files of interrupted writes are ignored).

    >>> import tempfile
    >>> step_checkpoints(tempfile.mkdtemp())
    []
    """
    return [p for _, p in _step_files(Path(directory))]


def latest_checkpoint(directory: str | os.PathLike) -> Path | None:
    """The checkpoint with the highest step in ``directory`` (temp files of interrupted writes are ignored).

    >>> import tempfile
    >>> latest_checkpoint(tempfile.mkdtemp()) is None
    True
    """
    files = _step_files(Path(directory))
    return files[-1][1] if files else None


def rotate_checkpoints(directory: str | os.PathLike, keep_last: int) -> list[Path]:
    """Delete all but the ``keep_last`` most recent step checkpoints, and temp files of interrupted writes.

    Assumes one writer per directory. Returns the deleted paths.

    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> for step in (1, 2, 3):
    ...     _ = save_checkpoint(checkpoint_path(d, step), {"step": step})
    >>> [p.name for p in rotate_checkpoints(d, keep_last=2)]
    ['step_0000000001.pt']
    """
    if keep_last < 1:
        raise ValueError(f"keep_last must be >= 1, got {keep_last}")
    directory = Path(directory)
    files = _step_files(directory)
    doomed = [p for _, p in files[:-keep_last]] + sorted(directory.glob(_TMP_GLOB))
    for p in doomed:
        p.unlink(missing_ok=True)
    return doomed

"""SORL's checkpoints: TorchRL's format (:mod:`torchrl.checkpoint`) with a content digest, the dataset's identity
and errors that name the problem.

Both entry scripts (``examples/sorl/train.py`` and ``examples/torchrl_native/train_sorl.py``) write the same
format through :class:`~torchrl_sorl.algorithms.SORLTrainer`: one directory per checkpoint in a
:class:`~torchrl.checkpoint.CheckpointRotation` (``checkpoint-<step>/manifest.json`` + components), published
atomically by TorchRL, tensors stored without pickle. What TorchRL's format does not check, this module adds:
the manifest carries a SHA-256 of every component's content (:func:`content_digest`), so a truncated or edited
file is refused (:func:`read_checkpoint`) instead of read as garbage; :class:`DatasetIdentity` refuses a resume on
another dataset. Espinosa-Dice et al., arXiv 2505.22866 (the reference saves flax pickles, unchecked).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Collection, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.checkpoint import Checkpoint, CheckpointRotation, resolve_checkpoint_path

__all__ = [
    "DIGEST_KEY",
    "CheckpointError",
    "CheckpointMismatchError",
    "CheckpointWriteError",
    "DatasetIdentity",
    "DivergedError",
    "NonFiniteLossError",
    "check_finite",
    "checkpoint_write",
    "content_digest",
    "dataset_fingerprint",
    "parameter_shapes",
    "verify_network_shapes",
    "read_checkpoint",
    "resolve_checkpoint",
    "saved_steps",
    "verify_checkpoint",
]

logger = logging.getLogger(__name__)

#: The manifest metadata entry holding :func:`content_digest` of the saved components.
DIGEST_KEY = "sorl_content_sha256"


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be read safely (corrupt, truncated or not weights-only)."""


class CheckpointMismatchError(ValueError):
    """A checkpoint written by a different run (task, dataset or network shapes)."""


class CheckpointWriteError(CheckpointError):
    """A checkpoint that could not be written (no space, no permission, an I/O error); the earlier ones are intact."""


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _mb(size: int) -> str:
    return f"{size / 2**20:.1f} MB"


@contextlib.contextmanager
def checkpoint_write(directory: str | os.PathLike, step: int, estimate: int) -> Iterator[None]:
    """Around one checkpoint write into ``directory``: make sure of the space first, and turn a failed write into
    :class:`CheckpointWriteError`, with the partial staging directory removed and the earlier checkpoints kept.

    The space needed is the newest checkpoint's size there, or ``estimate`` bytes before the first, plus a quarter
    and 256 KB. It is checked before writing because TorchRL writes tensors through memory maps, and a memory-mapped
    write to a full disk kills the process with SIGBUS instead of raising ``ENOSPC``. A write that fails anyway
    (``OSError``: no space, no permission, I/O) is named with the folder and the error.

    Examples:
        >>> import tempfile
        >>> with checkpoint_write(tempfile.mkdtemp(), step=10, estimate=2**70):
        ...     pass
        Traceback (most recent call last):
        ...
        torchrl_sorl.checkpoint.CheckpointWriteError: not enough space to write the checkpoint of update 10 in ...
    """
    directory = Path(directory)
    existing = list(saved_steps(directory).values())
    needed = int((_size(existing[-1]) if existing else estimate) * 1.25) + 2**18
    free = shutil.disk_usage(directory if directory.exists() else directory.parent).free
    kept = f"the earlier checkpoints ({len(existing)}) are intact" if existing else "no checkpoint was written yet"
    if free < needed:
        raise CheckpointWriteError(
            f"not enough space to write the checkpoint of update {step} in {directory}: it needs about "
            f"{_mb(needed)}, {_mb(free)} are free; {kept} (free some space, or move the run, then resume)")
    try:
        yield
    except OSError as error:
        for stage in directory.glob(".checkpoint-*"):  # TorchRL removes its stage itself unless that failed too
            shutil.rmtree(stage, ignore_errors=True)
        code = errno.errorcode.get(error.errno or 0, "I/O error")
        raise CheckpointWriteError(f"could not write the checkpoint of update {step} in {directory}: "
                                   f"{error.strerror or error} ({code}); {kept}") from None


class DivergedError(FloatingPointError):
    """The parameters' norm jumped by orders of magnitude since the last checkpoint; raised instead of saving."""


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


def _feed(digest: Any, path: str, value: Any) -> None:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().contiguous()
        digest.update(f"{path}|{value.dtype}|{tuple(value.shape)}|".encode())
        digest.update(value.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(value, Mapping):
        for key in sorted(value, key=str):
            _feed(digest, f"{path}.{key}", value[key])
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            _feed(digest, f"{path}[{index}]", item)
    else:
        digest.update(f"{path}={json.dumps(value)}".encode())


def content_digest(components: Mapping[str, Any]) -> str:
    """SHA-256 of checkpoint components: each one's ``state_dict()`` (or the value itself, for a JSON component).

    Live objects and their read-back state give the same digest (keys compared as strings, tuples as lists),
    so the digest written in the manifest at save time checks the files at load time.

    >>> content_digest({"w": {"a": torch.ones(2)}}) == content_digest({"w": {"a": torch.ones(2)}})
    True
    >>> content_digest({"w": {"a": torch.ones(2)}}) == content_digest({"w": {"a": torch.zeros(2)}})
    False
    """
    digest = hashlib.sha256()
    for name in sorted(components):
        component = components[name]
        _feed(digest, name, component.state_dict() if hasattr(component, "state_dict") else component)
    return digest.hexdigest()


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """The checkpoint at ``path``, or the newest one of a checkpoint directory (:class:`CheckpointRotation`).

    >>> import tempfile
    >>> resolve_checkpoint(tempfile.mkdtemp())
    Traceback (most recent call last):
    ...
    torchrl_sorl.checkpoint.CheckpointError: no checkpoint at ...
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}: the path does not exist")
    try:
        return resolve_checkpoint_path(path)
    except FileNotFoundError:
        raise CheckpointError(
            f"no checkpoint at {path}: expected a torchrl.checkpoint checkpoint (a directory with manifest.json, "
            "as SORLTrainer writes them: <run>/checkpoints/checkpoint-<step>) or a directory of them"
        ) from None


def saved_steps(directory: str | os.PathLike) -> dict[int, Path]:
    """The checkpoints of a checkpoint directory by update count (TorchRL's manifest entry ``optim_steps``).

    >>> import tempfile
    >>> saved_steps(tempfile.mkdtemp())
    {}
    """
    if not Path(directory).is_dir():
        return {}
    found = CheckpointRotation(directory, keep_last=1).checkpoints()
    return dict(sorted((int(Checkpoint.manifest(path)["metadata"]["optim_steps"]), path) for path in found))


def read_checkpoint(path: str | os.PathLike, components: Collection[str] | None = None) -> dict[str, Any]:
    """The stored state of a checkpoint's ``components`` (all by default), checked against the manifest's digest.

    ``path`` is a checkpoint or a checkpoint directory (its newest, :func:`resolve_checkpoint`). Every component
    is read (without pickle) to check the digest, so a truncated, edited or partly missing checkpoint raises
    :class:`CheckpointError`; a checkpoint written without a digest (by TorchRL's own trainers) is read unchecked,
    only ``components``, with a log line.

    >>> # state = read_checkpoint("outputs/<task>/seed0/checkpoints", ["config", "loss_module"])
    """
    path = resolve_checkpoint(path)
    try:
        manifest = Checkpoint.manifest(path)
        expected = manifest.get("metadata", {}).get(DIGEST_KEY)
        names = set(manifest["components"])
        missing = set(components or ()) - names
        if missing:
            raise CheckpointError(f"{path} has no component(s) {sorted(missing)} (it holds {sorted(names)})")
        read = names if expected is not None or components is None else set(components)
        stored = {name: Checkpoint.read_component(path, name) for name in sorted(read)}
    except CheckpointError:
        raise
    except Exception as err:  # torchrl raises its CheckpointError, OSError, ValueError or KeyError, by the damage
        raise CheckpointError(f"cannot read {path}: it is damaged or incomplete ({type(err).__name__}: {err})") from err
    if expected is None:
        logger.warning("%s has no %s in its manifest (not written by SORLTrainer): its content is not verified",
                       path, DIGEST_KEY)
    elif content_digest(stored) != expected:
        raise CheckpointError(f"refusing {path}: its content does not match the digest in its manifest (a file was "
                              "truncated, edited or replaced after it was saved)")
    return stored if components is None else {name: stored[name] for name in components}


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


def verify_network_shapes(saved: Mapping[str, Any], loss: nn.Module, *, source: Any = "checkpoint") -> None:
    """Raise :class:`CheckpointMismatchError` naming every tensor of a saved loss ``state_dict`` whose shape differs
    from ``loss``'s (a clear refusal, not an error from inside ``load_state_dict``).

    >>> verify_network_shapes(torch.nn.Linear(3, 2).state_dict(), torch.nn.Linear(3, 2))
    """
    verify_checkpoint({"parameter_shapes": parameter_shapes({"loss": saved})},
                      {"parameter_shapes": parameter_shapes({"loss": loss})}, source=source)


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


def parameter_shapes(modules: Mapping[str, nn.Module | Mapping[str, Any]]) -> dict[str, list[int]]:
    """The shape of every tensor in each module's ``state_dict`` (or in a stored one), as ``{"name.key": [sizes]}``.

    >>> parameter_shapes({"actor": torch.nn.Linear(3, 2)})
    {'actor.weight': [2, 3], 'actor.bias': [2]}
    """
    return {
        f"{name}.{key}": list(value.shape)
        for name, module in modules.items()
        for key, value in (module.state_dict() if isinstance(module, nn.Module) else module).items()
        if isinstance(value, torch.Tensor)
    }


class DatasetIdentity:
    """A checkpoint component that records which dataset a run trains on and refuses to resume on another.

    Saved instead of the dataset itself (which TorchRL's trainer would otherwise copy into every checkpoint):
    its size and :func:`dataset_fingerprint` (of ``sample_rows`` evenly spaced rows, every row by default),
    computed once.

    Examples:
        >>> from tensordict import TensorDict
        >>> ident = DatasetIdentity(TensorDict(observation=torch.zeros(4, 2), batch_size=[4]))
        >>> ident.load_state_dict(ident.state_dict())
        >>> other = DatasetIdentity(TensorDict(observation=torch.ones(4, 2), batch_size=[4]))
        >>> other.load_state_dict(ident.state_dict())
        Traceback (most recent call last):
        ...
        torchrl_sorl.checkpoint.CheckpointMismatchError: the checkpoint was trained on another dataset: ...
    """

    def __init__(self, data: TensorDictBase, *, sample_rows: int | None = None) -> None:
        self.identity = {"num_transitions": int(data.shape[0]),
                         "fingerprint": dataset_fingerprint(data.exclude("index"), sample_rows=sample_rows)}

    def state_dict(self) -> dict[str, Any]:
        return dict(self.identity)

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        saved = {k: state_dict[k] for k in self.identity}
        saved["num_transitions"] = int(saved["num_transitions"])
        if saved != self.identity:
            raise CheckpointMismatchError(
                f"the checkpoint was trained on another dataset: saved {saved}, this run's dataset {self.identity}"
            )

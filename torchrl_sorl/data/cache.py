"""Memory-mapped cache of converted datasets, so that a second load skips parsing and conversion.

An entry is a directory written by ``TensorDict.memmap_`` under a key that hashes the source file's
path, size and modification time plus the conversion options; it is built in a temporary directory
and renamed into place, so an interrupted conversion never leaves an entry that looks complete.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from tensordict import TensorDict

logger = logging.getLogger(__name__)

#: Bump when the converted layout changes, to invalidate old entries.
CACHE_VERSION = 1


def cache_dir_for(source: str, cache_dir: str | Path | None = None) -> Path:
    """``cache_dir`` if given, else ``$TORCHRL_SORL_CACHE/<source>`` or ``~/.cache/torchrl_sorl/<source>``.

    >>> cache_dir_for("ogbench", "/tmp/c").as_posix()
    '/tmp/c'
    """
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    root = os.environ.get("TORCHRL_SORL_CACHE", "~/.cache/torchrl_sorl")
    return Path(root).expanduser() / source


def cache_key(source: str | Path, **options: object) -> str:
    """A key that changes when the file at ``source`` or any option changes.

    >>> len(cache_key(__file__, split="train"))
    16
    """
    path = Path(source).expanduser().resolve()
    stat = path.stat()
    payload = json.dumps(
        [CACHE_VERSION, str(path), stat.st_size, stat.st_mtime_ns, options],
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def cached(
    build: Callable[[], TensorDict], *, directory: str | Path, name: str, key: str
) -> TensorDict:
    """Return the memory-mapped entry ``directory/name-key``, building it with ``build()`` if absent.

    >>> import torch
    >>> td = cached(lambda: TensorDict({"x": torch.ones(2)}, [2]),
    ...             directory=tempfile.mkdtemp(), name="toy", key="0")
    >>> td["x"].tolist()
    [1.0, 1.0]
    """
    directory = Path(directory).expanduser()
    entry = directory / f"{name}-{key}"
    if (entry / "meta.json").exists():
        logger.info("loading cached dataset %s", entry)
        return TensorDict.load_memmap(entry)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=directory))
    try:
        build().memmap_(tmp)
        try:
            os.replace(tmp, entry)
        except OSError:  # another process finished the same entry first
            if not (entry / "meta.json").exists():
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("cached converted dataset at %s", entry)
    return TensorDict.load_memmap(entry)

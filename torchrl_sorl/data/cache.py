"""Memory-mapped cache of converted datasets, so that a second load skips parsing and conversion.

An entry is a directory written by ``TensorDict.memmap_`` under a key that hashes the source file's
path, size, modification time and content (:func:`content_digest`) plus the conversion options; it is
built in a temporary directory and renamed into place, so an interrupted conversion never leaves an entry
that looks complete.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path

from tensordict import TensorDict

logger = logging.getLogger(__name__)

#: Bump when the converted layout changes, to invalidate old entries.
CACHE_VERSION = 2


def cache_dir_for(source: str, cache_dir: str | Path | None = None) -> Path:
    """``cache_dir`` if given, else ``$TORCHRL_SORL_CACHE/<source>`` or ``~/.cache/torchrl_sorl/<source>``.

    >>> cache_dir_for("ogbench", "/tmp/c").as_posix()
    '/tmp/c'
    """
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    root = os.environ.get("TORCHRL_SORL_CACHE", "~/.cache/torchrl_sorl")
    return Path(root).expanduser() / source


def content_digest(path: str | Path) -> str:
    """What identifies the content of the file at ``path``, cheaply: for a zip (every ``.npz``) its central
    directory, i.e. each member's name, sizes and CRC-32 of its uncompressed bytes (the writer computes the
    CRC from the data and ``np.load`` verifies it), read without touching the data; for any other file the
    SHA-256 of its bytes.

    A file rewritten in place with other values of the same size and its modification time restored gets
    another digest (a changed array has another CRC-32, but for a 2**-32 collision).

    >>> len(content_digest(__file__))
    64
    """
    try:
        with zipfile.ZipFile(path) as archive:
            members = [(i.filename, i.CRC, i.file_size, i.compress_size) for i in archive.infolist()]
        return json.dumps(members)
    except zipfile.BadZipFile:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        return digest.hexdigest()


def cache_key(source: str | Path, **options: object) -> str:
    """A key that changes when the file at ``source`` (its path, size, time or :func:`content_digest`) or
    any option changes.

    >>> len(cache_key(__file__, split="train"))
    16
    """
    path = Path(source).expanduser().resolve()
    stat = path.stat()
    payload = json.dumps(
        [CACHE_VERSION, str(path), stat.st_size, stat.st_mtime_ns, content_digest(path), options],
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

"""Shared by the whole suite: under pytest-xdist (``-n``, set in pyproject.toml), each worker gets its share of the
cores for its math threads, and so do the scripts it starts; two workers with a thread per core each would
oversubscribe the CPU (seen here: a 9 s learning test took 200 s)."""

from __future__ import annotations

import os

import pytest


def pytest_configure(config: pytest.Config) -> None:
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers is None:  # not a worker: the controller, or a run with -n 0
        return
    import torch

    threads = max(1, len(os.sched_getaffinity(0)) // int(workers))
    torch.set_num_threads(threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))  # the subprocesses' torch reads it at start


@pytest.fixture(autouse=True)
def _compile_cache_stays_with_its_test(monkeypatch: pytest.MonkeyPatch) -> None:
    """``use_compile_cache`` (called by every updater built from a config) points torch.compile's caches at a
    folder for the rest of the process; without this, one test's folder (``./compile_cache`` from ``output_dir=.``)
    caught every later compile of the worker, in the checkout."""
    for name in ("TORCHINDUCTOR_CACHE_DIR", "TRITON_CACHE_DIR"):
        if name in os.environ:
            monkeypatch.setenv(name, os.environ[name])
        else:
            monkeypatch.delenv(name, raising=False)

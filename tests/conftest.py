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

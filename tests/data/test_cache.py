from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict

from torchrl_sorl.data.cache import cache_key, cached


def test_failed_build_leaves_nothing(tmp_path):
    def build():
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        cached(build, directory=tmp_path, name="x", key="k")
    assert list(tmp_path.iterdir()) == []


def test_entry_reused_and_key_follows_the_file(tmp_path):
    calls = []

    def build():
        calls.append(1)
        return TensorDict({"x": torch.arange(3.0)}, [3])

    first = cached(build, directory=tmp_path / "c", name="x", key="k")
    second = cached(build, directory=tmp_path / "c", name="x", key="k")
    assert len(calls) == 1 and second["x"].tolist() == first["x"].tolist() == [0.0, 1.0, 2.0]
    source = tmp_path / "data.npz"
    source.write_bytes(b"a")
    key = cache_key(source, env=None)
    assert cache_key(source, env="e") != key
    os.utime(source, ns=(1, 1))
    assert cache_key(source, env=None) != key

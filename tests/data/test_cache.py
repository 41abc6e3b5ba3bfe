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


def test_content_rewritten_in_place_with_size_and_time_kept_is_not_served_stale(tmp_path):
    """The file rewritten with other values of the same shapes (same size) and its mtime put back: another key,
    and the loader reads the new values (it trained on the stale entry before)."""
    import numpy as np

    from torchrl_sorl.data import load_ogbench

    terminals = np.zeros(10, bool)
    terminals[[4, 9]] = True
    arrays = {"observations": np.zeros((10, 3), np.float32), "actions": np.zeros((10, 2), np.float32),
              "terminals": terminals}
    path = tmp_path / "pointmaze-medium-navigate-v0.npz"
    np.savez(path, **arrays)

    def load():
        return load_ogbench("pointmaze-medium-navigate-v0", dataset_path=path, cache_dir=tmp_path / "c")[:]

    first, stat, key = load(), path.stat(), cache_key(path, env=None)
    np.savez(path, **{**arrays, "observations": arrays["observations"] + 1})
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert (path.stat().st_size, path.stat().st_mtime_ns) == (stat.st_size, stat.st_mtime_ns)
    assert cache_key(path, env=None) != key
    assert torch.equal(load()["observation"], first["observation"] + 1)
    plain = tmp_path / "plain.bin"  # not a zip: its bytes are hashed
    plain.write_bytes(b"abcd")
    before, stat = cache_key(plain), plain.stat()
    plain.write_bytes(b"abce")
    os.utime(plain, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert cache_key(plain) != before

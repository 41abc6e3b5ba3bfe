from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from torchrl_sorl.data import generate_ogbench_dataset, load_ogbench
from torchrl_sorl.data import generation as gen
from torchrl_sorl.data.__main__ import main
from torchrl_sorl.data.ogbench import quiet_ogbench

ogbench = pytest.importorskip("ogbench")

DTYPES = {"observations": np.float32, "actions": np.float32, "terminals": np.bool_,
          "qpos": np.float32, "qvel": np.float32, "button_states": np.int64}  # fmt: skip


def _check_file(path, steps, episodes, keys):
    raw = np.load(path)
    assert sorted(raw.files) == sorted(keys)
    for key in keys:
        assert raw[key].dtype == DTYPES[key], key
        assert len(raw[key]) == steps * episodes
    assert np.flatnonzero(raw["terminals"]).tolist() == [
        steps * (i + 1) - 1 for i in range(episodes)
    ]
    assert np.abs(raw["actions"]).max() <= 1.0


def test_tiny_cube_and_maze_files(cube_npz, maze_npz):
    base = ["observations", "actions", "terminals", "qpos", "qvel"]
    _check_file(cube_npz, 60, 2, base)
    _check_file(cube_npz.with_name("cube-single-play-v0-val.npz"), 60, 1, base)
    _check_file(maze_npz, 200, 3, base)
    assert not list(cube_npz.parent.glob(".*tmp"))


@pytest.mark.parametrize(
    ("dataset", "task"), [("puzzle-3x3-play-v0", "task4"), ("scene-play-v0", "task2")]
)
def test_button_envs_load_in_ogbench_and_ours(dataset, task, tmp_path):
    out = tmp_path / f"{dataset}.npz"
    generate_ogbench_dataset(
        dataset, out, num_episodes=1, num_val_episodes=1, max_episode_steps=25, progress=False
    )
    _check_file(
        out, 25, 1, ["observations", "actions", "terminals", "qpos", "qvel", "button_states"]
    )
    name = dataset.replace("-v0", f"-singletask-{task}-v0")
    with quiet_ogbench():
        _, train, _ = ogbench.make_env_and_datasets(name, dataset_path=str(out))
    td = load_ogbench(name, dataset_path=out, use_cache=False).storage[:]
    np.testing.assert_array_equal(td["next", "reward"].numpy()[:, 0], train["rewards"])
    np.testing.assert_array_equal(td["observation"].numpy(), train["observations"])


def test_same_data_for_any_worker_count(tmp_path):
    kw = {
        "num_episodes": 3,
        "num_val_episodes": 1,
        "max_episode_steps": 40,
        "seed": 7,
        "progress": False,
    }
    a, _ = generate_ogbench_dataset(
        "pointmaze-medium-navigate-v0", tmp_path / "a.npz", num_workers=1, **kw
    )
    b, _ = generate_ogbench_dataset(
        "pointmaze-medium-navigate-v0", tmp_path / "b.npz", num_workers=2, **kw
    )
    c, _ = generate_ogbench_dataset("pointmaze-medium-navigate-v0", tmp_path / "c.npz", num_workers=1,
                                    **{**kw, "seed": 8})  # fmt: skip
    ra, rb, rc = np.load(a), np.load(b), np.load(c)
    for key in ra.files:
        np.testing.assert_array_equal(ra[key], rb[key])
    assert not np.array_equal(ra["actions"], rc["actions"])


def test_interrupted_write_leaves_no_file(tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(gen.np, "savez_compressed", fail)
    with pytest.raises(KeyboardInterrupt):
        generate_ogbench_dataset("pointmaze-medium-navigate-v0", tmp_path / "x.npz", num_episodes=1,
                                 max_episode_steps=5, progress=False)  # fmt: skip
    assert list(tmp_path.iterdir()) == []


def test_unsupported_and_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="cannot generate 'antmaze-large-navigate-v0'"):
        generate_ogbench_dataset("antmaze-large-navigate-v0", tmp_path / "x.npz")
    with pytest.raises(ValueError, match="must end in .npz"):
        generate_ogbench_dataset("cube-single-play-v0", tmp_path / "x.h5", num_episodes=1)
    assert gen.GenerationConfig.from_name("pointmaze-giant-navigate-v0").max_episode_steps == 2001
    assert gen.GenerationConfig.from_name("cube-double-play-v0").noise == 0.1
    assert gen.GenerationConfig.from_name("pointmaze-large-navigate-v0").noise == 0.5
    assert gen.default_num_episodes("puzzle-4x6-play-v0") == 5000
    for steps in (-1, 0):  # an episode that never ends generated forever, memory growing
        with pytest.raises(ValueError, match=rf"max_episode_steps must be an integer >= 1 .*got {steps}"):
            generate_ogbench_dataset("pointmaze-medium-navigate-v0", tmp_path / "x.npz", max_episode_steps=steps)
    with pytest.raises(ValueError, match="num_workers must be an integer >= 1"):
        generate_ogbench_dataset("pointmaze-medium-navigate-v0", tmp_path / "x.npz", num_workers=0)
    assert list(tmp_path.iterdir()) == []


def _children(pid: int) -> list[int]:
    """Live child processes of ``pid`` (read from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    return False


def _pool_workers(pid: int) -> list[int]:
    return [c for c in _children(pid) if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]


def _generating(pid: int) -> bool:
    """The worker has made its MuJoCo env (its initializer ran), so it is in or about to start its episodes."""
    with contextlib.suppress(OSError):
        return b"mujoco" in Path(f"/proc/{pid}/maps").read_bytes()
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_exit_when_the_generating_process_is_killed(tmp_path):
    cmd = [sys.executable, "-m", "torchrl_sorl.data", "generate", "pointmaze-medium-navigate-v0", str(tmp_path / "x.npz"),
           "--num-episodes", "50", "--max-episode-steps", "1000000", "--workers", "2", "--no-progress"]  # fmt: skip
    workers: list[int] = []
    with subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[2]) as parent:
        try:
            deadline = time.monotonic() + 180  # imports take long on a busy 2-core machine
            while not (len(workers) == 2 and all(map(_generating, workers))) and time.monotonic() < deadline:
                time.sleep(0.5)
                workers = _pool_workers(parent.pid)
            assert len(workers) == 2, "the generator did not start its two workers"
        finally:
            parent.kill()  # kill -9: no clean-up code of the parent runs
    try:
        deadline = time.monotonic() + 15
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.25)
        assert not any(map(_alive, workers)), "generator workers outlived the process that started them"
    finally:
        for pid in filter(_alive, workers):
            os.kill(pid, signal.SIGKILL)


def test_cli_generate_convert(tmp_path, capsys):
    out = tmp_path / "pointmaze-medium-navigate-v0.npz"
    args = ["generate", "pointmaze-medium-navigate-v0", str(out), "--num-episodes", "2",
            "--max-episode-steps", "30", "--workers", "1", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    assert capsys.readouterr().out.split() == [str(out), str(out).replace(".npz", "-val.npz")]
    with pytest.raises(SystemExit):  # a file's statistics are the studies' (examples/sorl/compare_dataset.py)
        main(["info", str(out)])
    capsys.readouterr()
    name = "pointmaze-medium-navigate-singletask-task1-v0"
    assert (
        main(["convert", name, "--dataset-path", str(out), "--cache-dir", str(tmp_path / "c")]) == 0
    )
    assert capsys.readouterr().out.split() == [
        "train:",
        "58",
        "transitions",
        "val:",
        "29",
        "transitions",
    ]

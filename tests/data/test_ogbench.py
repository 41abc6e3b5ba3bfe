from __future__ import annotations

import re
import shutil
import time

import numpy as np
import pytest
from tensordict import MemoryMappedTensor
from torchrl.data.datasets import load_dataset

from torchrl_sorl.data import OGBenchName, load_ogbench
from torchrl_sorl.data.ogbench import make_env, quiet_ogbench
from torchrl_sorl.data.validation import ACTION_CLIP

ogbench = pytest.importorskip("ogbench")

CUBE = "cube-single-play-singletask-task2-v0"
MAZE = "pointmaze-medium-navigate-singletask-task1-v0"


def _reference(name, path):
    """OGBench's own reading of a local file (train, val)."""
    with quiet_ogbench():
        _, train, val = ogbench.make_env_and_datasets(name, dataset_path=str(path))
    return {"train": train, "val": val}


@pytest.mark.parametrize("split", ["train", "val"])
@pytest.mark.parametrize(("name", "fixture"), [(CUBE, "cube_npz"), (MAZE, "maze_npz")])
def test_values_equal_ogbench_reading(name, fixture, split, request, tmp_path):
    path = request.getfixturevalue(fixture)
    ref = _reference(name, path)[split]
    td = load_ogbench(name, dataset_path=path, split=split, cache_dir=tmp_path).storage[:]
    assert td.shape[0] == len(ref["observations"])
    np.testing.assert_array_equal(td["observation"].numpy(), ref["observations"])
    np.testing.assert_array_equal(td["next", "observation"].numpy(), ref["next_observations"])
    np.testing.assert_array_equal(
        td["action"].numpy(), np.clip(ref["actions"], -ACTION_CLIP, ACTION_CLIP)
    )
    # Relabelled rewards and masks are OGBench's own.
    np.testing.assert_array_equal(td["next", "reward"].numpy()[:, 0], ref["rewards"])
    np.testing.assert_array_equal(td["next", "terminated"].numpy()[:, 0], ref["masks"] == 0)
    done = td["next", "done"].numpy()[:, 0]
    np.testing.assert_array_equal(done, (ref["terminals"] == 1) | (ref["masks"] == 0))
    # Trajectory ends are where the episode index changes, and never crossed by next obs.
    episode = td["episode"].numpy()
    ends = np.flatnonzero(ref["terminals"])
    assert (np.diff(episode)[ends[:-1]] == 1).all()
    assert np.diff(episode).sum() == len(ends) - 1


@pytest.mark.parametrize(("name", "fixture"), [(CUBE, "cube_npz"), (MAZE, "maze_npz")])
def test_relabelled_successes_equal_ogbench(name, fixture, request, tmp_path):
    """Plant states that solve the task, so the relabelling comparison covers both reward values."""
    raw = dict(np.load(request.getfixturevalue(fixture)))
    env = make_env(OGBenchName.parse(name).env)
    with quiet_ogbench():
        env.reset()
    if "maze" in name:
        raw["qpos"][5:9, :2] = env.unwrapped.cur_goal_xy
    else:
        raw["qpos"][5:9, 14:17] = env.unwrapped._data.mocap_pos[0]
    path = tmp_path / f"{OGBenchName.parse(name).dataset}.npz"
    _write(path, **raw)
    ref = _reference(name, path)["train"]
    td = load_ogbench(name, dataset_path=path, use_cache=False).storage[:]
    np.testing.assert_array_equal(td["next", "reward"].numpy()[:, 0], ref["rewards"])
    np.testing.assert_array_equal(td["next", "terminated"].numpy()[:, 0], ref["masks"] == 0)
    assert td["next", "terminated"][5:9].all() and (td["next", "reward"][5:9] == 0).all()
    assert (td["next", "reward"] < 0).any()


def test_plain_dataset_name_has_no_reward(cube_npz, tmp_path):
    td = load_ogbench("cube-single-play-v0", dataset_path=cube_npz, cache_dir=tmp_path).storage[:]
    assert "reward" not in td["next"].keys()
    assert not td["next", "terminated"].any()
    raw = np.load(cube_npz)
    assert td["next", "done"].sum() == raw["terminals"].sum()


def test_dataset_dir_layout_and_registry(cube_npz, tmp_path):
    data_dir = tmp_path / "ogbench_data"
    data_dir.mkdir()
    for suffix in ("", "-val"):
        shutil.copy(cube_npz.with_name(f"cube-single-play-v0{suffix}.npz"), data_dir)
    rb = load_ogbench(CUBE, dataset_dir=data_dir, cache_dir=tmp_path / "c", batch_size=8)
    rb2 = load_dataset(
        f"ogbench:{CUBE}", dataset_dir=data_dir, cache_dir=tmp_path / "c", batch_size=8
    )
    assert (rb.storage[:] == rb2.storage[:]).all()
    assert rb2.sample()["next", "reward"].shape == (8, 1)


def test_cache_second_load_and_storages(cube_npz, tmp_path):
    t0 = time.perf_counter()
    first = load_ogbench(CUBE, dataset_path=cube_npz, cache_dir=tmp_path).storage[:]
    t1 = time.perf_counter()
    mm = load_ogbench(CUBE, dataset_path=cube_npz, cache_dir=tmp_path, storage="memmap")
    t2 = time.perf_counter()
    assert len(list(tmp_path.iterdir())) == 1  # one cache entry, no temporary left behind
    assert isinstance(mm.storage._storage["observation"], MemoryMappedTensor)
    assert (mm.storage[:] == first).all()
    assert t2 - t1 < t1 - t0  # no env, no relabelling the second time
    uncached = load_ogbench(CUBE, dataset_path=cube_npz, use_cache=False).storage[:]
    assert (uncached == first).all()


def test_name_parsing():
    assert OGBenchName.parse("puzzle-3x3-play-singletask-task4-v0") == OGBenchName(
        "puzzle-3x3-play-v0", "puzzle-3x3-singletask-task4-v0"
    )
    assert OGBenchName.parse("scene-play-singletask-v0").env == "scene-singletask-v0"
    with pytest.raises(ValueError, match="not an OGBench dataset name"):
        OGBenchName.parse("cube")


def _write(path, **arrays):
    np.savez(path, **arrays)
    np.savez(str(path).replace(".npz", "-val.npz"), **arrays)
    return path


def _good(n=10):
    rng = np.random.default_rng(0)
    term = np.zeros(n, bool)
    term[[4, n - 1]] = True
    return {"observations": rng.normal(size=(n, 4)).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(n, 2)).astype(np.float32), "terminals": term}  # fmt: skip


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda a: a.pop("actions"), r"missing key\(s\) \['actions'\]"),
        (lambda a: a.update(actions=a["actions"][:-1]), "mismatched lengths"),
        (lambda a: a["observations"].__setitem__((3, 0), np.nan), "'observations'.*NaN/inf.*row 3"),
        (lambda a: a["actions"].__setitem__((2, 1), -np.inf), "'actions'.*NaN/inf"),
        (lambda a: a.update({k: v[:0] for k, v in a.items()}), "empty"),
        (lambda a: a["terminals"].__setitem__(-1, False), "last trajectory is incomplete"),
        (lambda a: a.update(actions=a["actions"][:, 0]), "'actions' has shape"),
        (lambda a: a["terminals"].fill(True), "no transitions"),
        (lambda a: a.update(terminals=a["terminals"] * 2), "only 0/1"),
        (lambda a: a.update(terminals=np.stack([a["terminals"]] * 2, 1)), "'terminals' has shape"),
    ],
)
def test_bad_files(change, match, tmp_path):
    arrays = _good()
    change(arrays)
    path = _write(tmp_path / "cube-single-play-v0.npz", **arrays)
    with pytest.raises(ValueError, match=match) as err:
        load_ogbench("cube-single-play-v0", dataset_path=path, use_cache=False)
    assert str(path) in str(err.value)


def test_terminals_as_a_column_load_like_a_vector(tmp_path):
    arrays = _good()
    flat = load_ogbench("cube-single-play-v0", dataset_path=_write(tmp_path / "a.npz", **arrays), use_cache=False)
    column = _write(tmp_path / "b.npz", **{**arrays, "terminals": arrays["terminals"][:, None]})
    loaded = load_ogbench("cube-single-play-v0", dataset_path=column, use_cache=False)
    assert (loaded[:] == flat[:]).all()


def test_missing_qpos_for_singletask(tmp_path):
    arrays = _good()
    arrays["observations"] = arrays["observations"][:, :2]  # pointmaze's width: refused for another reason
    path = _write(tmp_path / "pointmaze-medium-navigate-v0.npz", **arrays)
    with pytest.raises(ValueError, match=r"missing key\(s\) \['qpos'\]"):
        load_ogbench(MAZE, dataset_path=path, use_cache=False)


def test_a_file_of_another_task_is_refused_by_loader_and_convert(tmp_path, capsys):
    """Observation width 4 for pointmaze (2): load_ogbench (so convert and training) refuses it with both
    widths, before relabelling (examples/sorl/compare_dataset.py's info and compare: tests/lab)."""
    from torchrl_sorl.data.__main__ import main as data_cli

    arrays = {**_good(), "qpos": np.zeros((10, 2), np.float32)}
    path = _write(tmp_path / "pointmaze-medium-navigate-v0.npz", **arrays)
    match = (r"pointmaze-medium-navigate-v0.npz: key 'observations' has width 4, but the environment "
             r"'pointmaze-medium-singletask-task1-v0' has width 2: the file belongs to another task")
    with pytest.raises(ValueError, match=match):
        load_ogbench(MAZE, dataset_path=path, use_cache=False)
    assert data_cli(["convert", MAZE, "--dataset-path", str(path), "--cache-dir", str(tmp_path / "cache")]) == 2
    assert re.search(match, capsys.readouterr().err)


def test_an_object_array_is_named_as_such(tmp_path):
    arrays = _good()
    arrays["observations"] = np.array([row for row in arrays["observations"]] + [None], dtype=object)[:-1]
    path = _write(tmp_path / "objects.npz", **arrays)
    with pytest.raises(ValueError, match=r"objects.npz: key 'observations' is an object array \(pickled Python "
                                         r"objects\), which is refused"):
        load_ogbench("cube-single-play-v0", dataset_path=path, use_cache=False)


def test_truncated_and_corrupt_files(cube_npz, tmp_path):
    truncated = tmp_path / "t.npz"
    truncated.write_bytes(cube_npz.read_bytes()[: cube_npz.stat().st_size // 2])
    with pytest.raises(ValueError, match="t.npz: cannot read"):
        load_ogbench("cube-single-play-v0", dataset_path=truncated, use_cache=False)
    corrupt = tmp_path / "c.npz"
    corrupt.write_bytes(b"not an npz file at all" * 10)
    with pytest.raises(ValueError, match="c.npz: cannot read"):
        load_ogbench("cube-single-play-v0", dataset_path=corrupt, use_cache=False)
    with pytest.raises(FileNotFoundError, match="generate it"):
        load_ogbench("cube-single-play-v0", dataset_dir=tmp_path / "none", use_cache=False)

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor

from torchrl_sorl.data import replay_buffer_from_arrays


def _arrays(n: int = 6, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, 3))
    return {
        "observations": obs[:-1],
        "actions": rng.uniform(-0.9, 0.9, size=(n, 2)),
        "rewards": rng.normal(size=n),
        "next_observations": obs[1:],
        "terminated": np.eye(n, dtype=bool)[2],
        "done": np.eye(n, dtype=bool)[2] | np.eye(n, dtype=bool)[n - 1],
    }


def test_round_trip_values_and_layout():
    a = _arrays()
    rb = replay_buffer_from_arrays(**a, batch_size=4)
    td = rb.storage[:]
    assert len(rb) == 6
    np.testing.assert_array_equal(td["observation"].numpy(), a["observations"].astype(np.float32))
    np.testing.assert_array_equal(
        td["next", "observation"].numpy(), a["next_observations"].astype(np.float32)
    )
    np.testing.assert_array_equal(td["action"].numpy(), a["actions"].astype(np.float32))
    np.testing.assert_array_equal(
        td["next", "reward"].numpy()[:, 0], a["rewards"].astype(np.float32)
    )
    assert td["observation"].dtype == torch.float32 and td["next", "reward"].shape == (6, 1)
    assert td["next", "terminated"][:, 0].tolist() == a["terminated"].tolist()
    assert td["next", "done"][:, 0].tolist() == a["done"].tolist()
    assert td["next", "truncated"][:, 0].tolist() == (a["done"] & ~a["terminated"]).tolist()
    assert td["episode"].tolist() == [0, 0, 0, 1, 1, 1]
    assert rb.sample()["action"].shape == (4, 2)


def test_torch_inputs_and_default_done():
    a = {k: torch.as_tensor(v) for k, v in _arrays().items()}
    del a["done"]
    td = replay_buffer_from_arrays(**a).storage[:]
    assert td["next", "done"][:, 0].tolist() == a["terminated"].tolist()


def test_memmap_storage(tmp_path):
    rb = replay_buffer_from_arrays(**_arrays(), storage="memmap", memmap_dir=tmp_path / "mm")
    assert isinstance(rb.storage._storage["observation"], MemoryMappedTensor)
    assert (tmp_path / "mm" / "meta.json").exists()
    np.testing.assert_array_equal(
        rb.storage[:]["action"].numpy(), _arrays()["actions"].astype(np.float32)
    )


def test_device_storage_without_cuda_errors():
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    with pytest.raises(ValueError, match="needs CUDA"):
        replay_buffer_from_arrays(**_arrays(), storage="device")


def test_actions_clipped_and_counted(caplog):
    a = _arrays()
    a["actions"][0] = [1.5, -1.0]
    with caplog.at_level(logging.WARNING, logger="torchrl_sorl.data.validation"):
        td = replay_buffer_from_arrays(**a).storage[:]
    assert td["action"][0].tolist() == pytest.approx([1 - 1e-5, -(1 - 1e-5)])
    assert "clipped 2 of 12" in caplog.text and "1 were outside" in caplog.text


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda a: a.update(actions=a["actions"][:-1]), "mismatched lengths"),
        (lambda a: a["observations"].__setitem__((1, 1), np.nan), "'observations'.*NaN/inf.*row 1"),
        (lambda a: a["rewards"].__setitem__(3, np.inf), "'rewards'.*NaN/inf"),
        (lambda a: a.update({k: v[:0] for k, v in a.items()}), "empty"),
        (
            lambda a: a.update(next_observations=a["next_observations"][:, :2]),
            "'next_observations' has shape",
        ),
        (lambda a: a.update(actions=a["actions"][:, 0]), "'actions' has shape"),
        (lambda a: a.update(done=np.zeros(6, bool)), "'terminated' is set where 'done' is not"),
        (lambda a: a.update(terminated=np.full(6, 2)), "only 0/1"),
    ],
)
def test_bad_input_errors(change, match):
    a = _arrays()
    change(a)
    with pytest.raises(ValueError, match=match):
        replay_buffer_from_arrays(**a)


def test_device_storage_on_a_named_device():
    rb = replay_buffer_from_arrays(**_arrays(), storage="device", device="cpu", batch_size=3)
    assert rb.sample()["observation"].device == torch.device("cpu")
    with pytest.raises(ValueError, match="needs storage='device'"):
        replay_buffer_from_arrays(**_arrays(), device="cpu")

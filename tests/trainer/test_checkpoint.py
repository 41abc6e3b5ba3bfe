from __future__ import annotations

import os
import random
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_sorl.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    NonFiniteLossError,
    capture_rng_state,
    check_finite,
    checkpoint_path,
    dataset_fingerprint,
    latest_checkpoint,
    load_checkpoint,
    parameter_shapes,
    restore_rng_state,
    rotate_checkpoints,
    save_checkpoint,
)

REPO = Path(__file__).resolve().parents[2]


def _draws() -> tuple[float, float, list[float], torch.Tensor]:
    return random.random(), random.gauss(0, 1), np.random.rand(3).tolist(), torch.randn(4)  # noqa: NPY002


def _run_state(net: nn.Module, opt: torch.optim.Optimizer, step: int) -> dict:
    return {
        "step": step,
        "task": "cube-single-play-singletask-task2-v0",
        "networks": {"net": net.state_dict()},
        "optimizers": {"net": opt.state_dict()},
        "rng": capture_rng_state(),
        "config": {"lr": 1e-3, "hidden": [8, 8], "name": "tiny"},
        "parameter_shapes": parameter_shapes({"net": net}),
    }


def _train(net: nn.Module, opt: torch.optim.Optimizer, steps: int) -> None:
    for _ in range(steps):
        x = torch.randn(16, 3)
        noise = torch.from_numpy(np.random.normal(size=(16, 1))).float()  # noqa: NPY002
        loss = (net(x) - x.sum(-1, keepdim=True) + noise * random.random()).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def _tiny(seed: int) -> tuple[nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 1))
    return net, torch.optim.Adam(net.parameters(), lr=1e-2)


def test_round_trip_and_rng_restore(tmp_path):
    net, opt = _tiny(0)
    _train(net, opt, 3)
    random.seed(1)
    np.random.seed(2)  # noqa: NPY002
    random.gauss(0, 1)  # leaves a cached gaussian in python's state
    path = save_checkpoint(tmp_path / "c.pt", _run_state(net, opt, 3))
    expected = _draws()
    loaded = load_checkpoint(path)
    assert loaded["step"] == 3 and loaded["config"] == {
        "lr": 1e-3,
        "hidden": [8, 8],
        "name": "tiny",
    }
    for key, value in net.state_dict().items():
        assert torch.equal(loaded["networks"]["net"][key], value)
    restore_rng_state(loaded["rng"])
    again = _draws()
    assert again[:3] == expected[:3] and torch.equal(again[3], expected[3])


def test_exact_resume_matches_uninterrupted_run(tmp_path):
    steps = 5
    net, opt = _tiny(0)
    _train(net, opt, steps)
    save_checkpoint(checkpoint_path(tmp_path, steps), _run_state(net, opt, steps))
    _train(net, opt, steps)
    uninterrupted = {k: v.clone() for k, v in net.state_dict().items()}

    torch.manual_seed(99)  # the resumed process starts from another RNG state
    resumed, resumed_opt = _tiny(1)
    state = load_checkpoint(
        latest_checkpoint(tmp_path),
        expected={"parameter_shapes": parameter_shapes({"net": resumed})},
    )
    resumed.load_state_dict(state["networks"]["net"])
    resumed_opt.load_state_dict(state["optimizers"]["net"])
    restore_rng_state(state["rng"])
    _train(resumed, resumed_opt, steps)
    for key, value in resumed.state_dict().items():
        assert torch.equal(value, uninterrupted[key]), key


def test_mismatch_names_field_and_both_values(tmp_path):
    net, opt = _tiny(0)
    state = _run_state(net, opt, 0)
    state["dataset_fingerprint"] = "aaaa"
    path = save_checkpoint(tmp_path / "c.pt", state)
    with pytest.raises(
        CheckpointMismatchError,
        match=r"task is 'cube-single-play-singletask-task2-v0' in the checkpoint but 'scene-play-singletask-task2-v0'",
    ):
        load_checkpoint(path, expected={"task": "scene-play-singletask-task2-v0"})
    with pytest.raises(
        CheckpointMismatchError, match=r"dataset_fingerprint is 'aaaa' in the checkpoint but 'bbbb'"
    ):
        load_checkpoint(path, expected={"dataset_fingerprint": "bbbb"})
    wider = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 1))
    with pytest.raises(
        CheckpointMismatchError,
        match=r"parameter_shapes.net.0.weight is \[8, 3\] in the checkpoint but \[16, 3\]",
    ):
        load_checkpoint(path, expected={"parameter_shapes": parameter_shapes({"net": wider})})
    with pytest.raises(CheckpointMismatchError, match=r"seed is missing from the checkpoint"):
        load_checkpoint(path, expected={"seed": 0})
    matching = {
        "task": state["task"],
        "dataset_fingerprint": "aaaa",
        "parameter_shapes": parameter_shapes({"net": net}),
    }
    assert load_checkpoint(path, expected=matching)["step"] == 0


def test_pickle_with_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.pt"
    torch.save({"step": 1, "payload": Exploit()}, path)
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(path)
    assert not marker.exists()
    with pytest.raises(CheckpointError, match="weights_only"):
        save_checkpoint(tmp_path / "unsafe.pt", {"payload": Exploit()})
    assert not (tmp_path / "unsafe.pt").exists() and not list(tmp_path.glob(".*.tmp"))


def test_truncated_file_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"w": torch.randn(1000)})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(path)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "absent.pt")


@pytest.mark.parametrize("die_in", ["torch.save", "os.fsync", "os.replace"])
def test_kill_during_write_keeps_previous_checkpoint(tmp_path, die_in):
    """A process killed (os._exit: no cleanup, no flush) at each stage of a write leaves the old file intact."""
    script = textwrap.dedent(
        f"""
        import os, torch
        from torchrl_sorl.checkpoint import checkpoint_path, save_checkpoint
        d = {str(tmp_path)!r}
        save_checkpoint(checkpoint_path(d, 1), {{"step": 1, "w": torch.ones(3)}})
        if {die_in!r} == "torch.save":
            real_save = torch.save
            def dying_save(obj, f, *a, **k):
                f.write(b"PK\\x03\\x04 half a checkpoint")
                os._exit(9)
            torch.save = dying_save
        elif {die_in!r} == "os.fsync":
            os.fsync = lambda fd: os._exit(9)
        else:
            os.replace = lambda src, dst: os._exit(9)
        save_checkpoint(checkpoint_path(d, 1), {{"step": 2, "w": torch.zeros(3)}})
        """
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 9, proc.stderr
    assert list(tmp_path.glob(".*.tmp")), "the interrupted write should have left its temp file"
    assert latest_checkpoint(tmp_path) == checkpoint_path(tmp_path, 1)
    state = load_checkpoint(checkpoint_path(tmp_path, 1))
    assert state["step"] == 1 and torch.equal(state["w"], torch.ones(3))
    assert rotate_checkpoints(tmp_path, keep_last=1) and not list(tmp_path.glob(".*.tmp"))


def test_latest_and_rotation(tmp_path):
    assert latest_checkpoint(tmp_path / "missing") is None
    for step in (5, 10, 100, 20):
        save_checkpoint(checkpoint_path(tmp_path, step), {"step": step})
    (tmp_path / "notes.txt").write_text("not a checkpoint")
    assert latest_checkpoint(tmp_path) == checkpoint_path(tmp_path, 100)
    removed = rotate_checkpoints(tmp_path, keep_last=2)
    assert sorted(p.name for p in removed) == [checkpoint_path(tmp_path, s).name for s in (5, 10)]
    assert sorted(p.name for p in tmp_path.glob("step_*.pt")) == [
        checkpoint_path(tmp_path, s).name for s in (20, 100)
    ]
    assert (tmp_path / "notes.txt").exists()
    with pytest.raises(ValueError):
        rotate_checkpoints(tmp_path, keep_last=0)


def test_dataset_fingerprint():
    torch.manual_seed(0)
    data = TensorDict(
        {"observation": torch.randn(50, 4), "next": {"reward": torch.randn(50, 1)}}, batch_size=[50]
    )
    base = dataset_fingerprint(data)
    assert base == dataset_fingerprint(data.clone())
    as_numpy = {
        "next.reward": data["next", "reward"].numpy(),
        "observation": data["observation"].numpy(),
    }
    assert dataset_fingerprint(as_numpy) == base
    changed = data.clone()
    changed["next", "reward"][17] += 1e-3
    assert dataset_fingerprint(changed) != base
    assert dataset_fingerprint(data[:-1]) != base
    assert dataset_fingerprint(data.apply(lambda t: t.double())) != base
    assert dataset_fingerprint(data.apply(lambda t: t.bfloat16())) != base
    with pytest.raises(TypeError, match="expected a tensor"):
        dataset_fingerprint({"observation": [1.0, 2.0]})
    # 6 evenly spaced rows (0, 10, 20, 29, 39, 49) are hashed: row 17 goes unseen, row 0 does not.
    sampled = dataset_fingerprint(data, sample_rows=6)
    assert dataset_fingerprint(changed, sample_rows=6) == sampled
    changed["observation"][0, 0] += 1.0
    assert dataset_fingerprint(changed, sample_rows=6) != sampled


def _td3bc(seed: int):
    from torchrl.data import Bounded
    from torchrl.modules import MLP, Actor, ValueOperator
    from torchrl.objectives import SoftUpdate, TD3BCLoss

    torch.manual_seed(seed)
    spec = Bounded(-1, 1, (2,))
    actor = Actor(MLP(in_features=3, out_features=2, num_cells=[8]), spec=spec)
    qvalue = ValueOperator(
        MLP(in_features=5, out_features=1, num_cells=[8]), in_keys=["observation", "action"]
    )
    loss = TD3BCLoss(actor, qvalue, action_spec=spec)
    # Built eagerly: a lazily built estimator adds a buffer (gamma) to the state_dict at the first forward.
    loss.make_value_estimator(gamma=0.99)
    SoftUpdate(loss, tau=0.005)
    return loss, torch.optim.Adam(loss.parameters(), lr=1e-3)


def test_torchrl_loss_module_state_is_weights_only_safe(tmp_path):
    loss, opt = _td3bc(0)
    batch = TensorDict(
        {
            "observation": torch.randn(4, 3),
            "action": torch.rand(4, 2) * 2 - 1,
            "next": {
                "observation": torch.randn(4, 3),
                "reward": torch.randn(4, 1),
                "done": torch.zeros(4, 1, dtype=torch.bool),
                "terminated": torch.zeros(4, 1, dtype=torch.bool),
            },
        },
        [4],
    )
    out = loss(batch)
    opt.zero_grad()
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    opt.step()
    shapes = parameter_shapes({"loss": loss})
    assert shapes["loss.actor_network_params.module.0.weight"] == [8, 3]
    path = save_checkpoint(
        tmp_path / "c.pt",
        {"loss": loss.state_dict(), "opt": opt.state_dict(), "parameter_shapes": shapes},
    )
    fresh, fresh_opt = _td3bc(1)
    state = load_checkpoint(path, expected={"parameter_shapes": parameter_shapes({"loss": fresh})})
    fresh.load_state_dict(state["loss"])
    fresh_opt.load_state_dict(state["opt"])
    for key, value in loss.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value), key


def test_check_finite_names_term_and_step():
    check_finite({"loss_actor": torch.tensor(2.0), "loss_qvalue": torch.ones(3)}, step=7)
    check_finite({}, step=0)
    bad = {"loss_actor": torch.tensor(1.0), "loss_qvalue": torch.tensor([1.0, float("inf")])}
    with pytest.raises(NonFiniteLossError, match=r"at step 12: loss_qvalue=inf$"):
        check_finite(bad, step=12)

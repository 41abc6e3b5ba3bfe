"""SORL's checkpoint format (TorchRL's :mod:`torchrl.checkpoint` + a content digest), written by SORLTrainer: what
it holds, exact resume, refusal of damaged, foreign and other runs' checkpoints, and kills during a write."""

from __future__ import annotations

import json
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
from torchrl.checkpoint import Checkpoint

from tests.helpers import checkpointing_trainer
from torchrl_sorl.algorithms import SORLTrainer
from torchrl_sorl.checkpoint import (
    DIGEST_KEY,
    CheckpointError,
    CheckpointMismatchError,
    NonFiniteLossError,
    check_finite,
    dataset_fingerprint,
    parameter_shapes,
    read_checkpoint,
    saved_steps,
    verify_checkpoint,
)
from torchrl_sorl.trainer.run_dir import own_output_dir

REPO = Path(__file__).resolve().parents[1]


def _params(trainer: SORLTrainer) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in trainer.loss_module.state_dict().items()}


def test_a_checkpoint_holds_the_whole_state_and_its_digest(tmp_path):
    trainer = checkpointing_trainer(tmp_path, 6)
    trainer.train()
    assert list(saved_steps(tmp_path)) == [4, 6]  # every 2 updates and at the end, the newest 2 kept
    state = read_checkpoint(tmp_path)  # the newest
    assert {"loss_module", "trainer_module.optimization_stepper", "trainer_state", "rng", "replay_buffer"} <= set(state)
    assert state["trainer_state"]["_optim_count"] == 6
    assert state["replay_buffer"]["num_transitions"] == 32  # the dataset's identity, not a copy of it
    for key, value in trainer.loss_module.state_dict().items():
        assert torch.equal(state["loss_module"][key], value), key
    assert len(Checkpoint.manifest(saved_steps(tmp_path)[6])["metadata"][DIGEST_KEY]) == 64


def test_resume_continues_exactly_with_every_global_generator(tmp_path):
    """3 updates, a new process state (other seeds everywhere), restore, 3 more == 6 straight, and the draws of
    python's, numpy's and torch's global generators after the restore are the saved ones."""
    straight = checkpointing_trainer(tmp_path / "straight", 6, interval=3)
    straight.train()
    first = checkpointing_trainer(tmp_path / "resumed", 3, interval=3)
    first.train()
    draws = random.random(), np.random.rand(), torch.rand(1)  # noqa: NPY002
    random.seed(5), np.random.seed(5), torch.manual_seed(5)  # noqa: NPY002
    resumed = checkpointing_trainer(tmp_path / "resumed", 6, seed=1, interval=3).load_from_file(tmp_path / "resumed")
    assert resumed.completed_steps == 3
    restored = random.getstate(), np.random.get_state(), torch.get_rng_state()  # noqa: NPY002
    again = random.random(), np.random.rand(), torch.rand(1)  # noqa: NPY002
    assert again[:2] == draws[:2] and torch.equal(again[2], draws[2])
    random.setstate(restored[0]), np.random.set_state(restored[1]), torch.set_rng_state(restored[2])  # noqa: NPY002
    resumed.train()
    for key, value in _params(straight).items():
        assert torch.equal(resumed.loss_module.state_dict()[key], value), key


@pytest.mark.parametrize("damage", ["truncate a tensor file", "edit a tensor file", "edit the counters",
                                    "delete a component"])
def test_a_damaged_checkpoint_is_refused_before_anything_is_restored(tmp_path, damage):
    checkpointing_trainer(tmp_path, 4).train()
    path = saved_steps(tmp_path)[4]
    tensors = sorted(path.glob("components/*-loss_module/state/tensor_*.memmap"), key=lambda p: p.stat().st_size)
    if damage == "truncate a tensor file":  # TorchRL's own reader returns whatever the short file holds
        os.truncate(tensors[-1], tensors[-1].stat().st_size // 2)
    elif damage == "edit a tensor file":
        data = bytearray(tensors[-1].read_bytes())
        data[0] ^= 0xFF
        tensors[-1].write_bytes(bytes(data))
    elif damage == "edit the counters":
        (state_file,) = path.glob("components/*-trainer_state/state.json")
        state_file.write_text(state_file.read_text().replace("4", "40"))
    else:
        manifest = json.loads((path / "manifest.json").read_text())
        del manifest["components"]["rng"]
        (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="digest"):
        read_checkpoint(path)
    fresh = checkpointing_trainer(tmp_path / "other", 8, seed=3)
    before = _params(fresh)
    with pytest.raises(CheckpointError, match="digest"):
        fresh.load_from_file(path)
    assert fresh.completed_steps == 0
    assert all(torch.equal(v, before[k]) for k, v in fresh.loss_module.state_dict().items())


def test_a_foreign_file_is_refused_and_never_unpickled(tmp_path):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.pt"
    torch.save({"step": 1, "payload": Exploit()}, path)
    with pytest.raises(CheckpointError, match="no checkpoint at .*evil.pt: expected a torchrl.checkpoint"):
        read_checkpoint(path)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        read_checkpoint(tmp_path)  # a directory without checkpoints
    with pytest.raises(FileNotFoundError):
        read_checkpoint(tmp_path / "absent")
    assert not marker.exists()


def test_mismatch_names_field_and_both_values():
    net = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 1))
    record = {"task": "cube-single-play-singletask-task2-v0", "dataset_fingerprint": "aaaa",
              "parameter_shapes": parameter_shapes({"net": net})}
    with pytest.raises(CheckpointMismatchError, match=r"task is 'cube-single-play-singletask-task2-v0' in the "
                                                      r"checkpoint but 'scene-play-singletask-task2-v0'"):
        verify_checkpoint(record, {"task": "scene-play-singletask-task2-v0"})
    with pytest.raises(CheckpointMismatchError, match=r"dataset_fingerprint is 'aaaa' in the checkpoint but 'bbbb'"):
        verify_checkpoint(record, {"dataset_fingerprint": "bbbb"})
    wider = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 1))
    with pytest.raises(CheckpointMismatchError,
                       match=r"parameter_shapes.net.0.weight is \[8, 3\] in the checkpoint but \[16, 3\]"):
        verify_checkpoint(record, {"parameter_shapes": parameter_shapes({"net": wider})})
    with pytest.raises(CheckpointMismatchError, match=r"seed is missing from the checkpoint"):
        verify_checkpoint(record, {"seed": 0})
    verify_checkpoint(record, dict(record))
    assert parameter_shapes({"net": net.state_dict()}) == parameter_shapes({"net": net})


@pytest.mark.parametrize("die_in", ["a component", "the publishing rename"])
def test_kill_during_write_keeps_previous_checkpoint(tmp_path, die_in):
    """A process killed (os._exit: no cleanup) while TorchRL writes a checkpoint leaves the previous one intact; the
    next run in that directory removes the interrupted write's staging directory."""
    script = textwrap.dedent(
        f"""
        import os, torch
        from torchrl.checkpoint import Checkpoint, CheckpointRotation, StateDictCheckpointAdapter
        rotation, net = CheckpointRotation({str(tmp_path / "checkpoints")!r}, keep_last=2), torch.nn.Linear(2, 2)
        rotation.save(Checkpoint(net=net), step=1, metadata={{"optim_steps": 1}})
        if {die_in!r} == "a component":
            StateDictCheckpointAdapter.save = lambda *args, **kwargs: os._exit(9)
        else:
            os.replace = lambda src, dst: os._exit(9)
        with torch.no_grad():
            net.weight.zero_()
        rotation.save(Checkpoint(net=net), step=2, metadata={{"optim_steps": 2}})
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], env={**os.environ, "PYTHONPATH": str(REPO)},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 9, proc.stderr
    assert list((tmp_path / "checkpoints").glob(".checkpoint-*")), "the interrupted write should have left its stage"
    assert list(saved_steps(tmp_path / "checkpoints")) == [1]
    assert read_checkpoint(tmp_path / "checkpoints", ["net"])["net"]["weight"].abs().sum() > 0
    with own_output_dir(tmp_path, resume=True, overwrite=False):
        assert not list((tmp_path / "checkpoints").glob(".checkpoint-*"))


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


def test_check_finite_names_term_and_step():
    check_finite({"loss_actor": torch.tensor(2.0), "loss_qvalue": torch.ones(3)}, step=7)
    check_finite({}, step=0)
    bad = {"loss_actor": torch.tensor(1.0), "loss_qvalue": torch.tensor([1.0, float("inf")])}
    with pytest.raises(NonFiniteLossError, match=r"at step 12: loss_qvalue=inf$"):
        check_finite(bad, step=12)

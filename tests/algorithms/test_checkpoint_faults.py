"""A checkpoint write that fails (a full disk, no permission): one clear error, no partial stage left, the earlier
checkpoints intact, and the run resumable once the problem is gone. A full disk is a real small tmpfs where this
process may mount one (root in a container), otherwise the fault is injected at the write call; a read-only folder
is injected (root, as these tests run, writes through any permission bits)."""

from __future__ import annotations

import errno
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from torchrl.checkpoint import Checkpoint

from tests.helpers import checkpointing_trainer
from tests.trainer.configs import ROOT, SCRIPT_ENV, tiny_overrides
from torchrl_sorl.checkpoint import CheckpointWriteError, read_checkpoint, saved_steps


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs (the issue's case), or a skip where mounting is not permitted."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip()}); the injected faults below cover it")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def _intact(directory: Path) -> list[int]:
    steps = list(saved_steps(directory))
    for step in steps:  # each one readable and its digest right
        read_checkpoint(saved_steps(directory)[step], ["loss_module"])
    assert not list(directory.glob(".checkpoint-*")), list(directory.iterdir())  # no partial stage
    return steps


def test_a_full_disk_is_refused_before_the_write_with_the_space_it_needs(small_disk, tmp_path):
    """Without the check the memory-mapped write dies with SIGBUS; with it the save is refused whole."""
    directory = small_disk / "checkpoints"
    trainer = checkpointing_trainer(directory, 10_000, interval=1)
    trainer.checkpoint_rotation.keep_last = 10_000  # every checkpoint stays: the disk fills
    with pytest.raises(CheckpointWriteError, match=r"not enough space to write the checkpoint of update \d+ in .*"
                                                   r"it needs about .* MB, .* MB are free; the earlier checkpoints"):
        trainer.train()
    steps = _intact(directory)
    assert steps and max(steps) == trainer.completed_steps - 1  # the update whose save was refused is not lost data
    moved = tmp_path / "moved"
    shutil.copytree(directory, moved)
    resumed = checkpointing_trainer(moved, max(steps) + 3, interval=1).load_from_file(moved)
    resumed.train()
    assert max(saved_steps(moved)) == max(steps) + 3


def test_a_full_disk_injected_at_the_space_check(tmp_path, monkeypatch):
    trainer = checkpointing_trainer(tmp_path, 6)
    calls = {"n": 0}
    real = shutil.disk_usage

    def filling(path):
        calls["n"] += 1
        usage = real(path)
        return usage._replace(free=0) if calls["n"] > 1 else usage

    monkeypatch.setattr("torchrl_sorl.checkpoint.shutil.disk_usage", filling)
    with pytest.raises(CheckpointWriteError, match="not enough space .* update 4 .* the earlier checkpoints \\(1\\)"):
        trainer.train()
    assert _intact(tmp_path) == [2]


@pytest.mark.parametrize("error", [PermissionError(errno.EACCES, "Permission denied"),
                                   OSError(errno.ENOSPC, "No space left on device"),
                                   OSError(errno.EIO, "Input/output error")])
def test_a_failed_write_leaves_no_stage_and_names_the_folder_and_the_error(tmp_path, monkeypatch, error):
    trainer = checkpointing_trainer(tmp_path, 6)
    real_save = Checkpoint.save

    def failing(self, path, **kwargs):
        if saved_steps(tmp_path):  # the first write succeeds, the second fails half-way
            stage = Path(path).parent / f".{Path(path).name}.stage-injected"
            stage.mkdir()
            (stage / "part").write_bytes(b"x" * 100)
            raise error
        return real_save(self, path, **kwargs)

    monkeypatch.setattr(Checkpoint, "save", failing)
    code = errno.errorcode[error.errno]
    with pytest.raises(CheckpointWriteError, match=rf"could not write the checkpoint of update 4 in {tmp_path}: "
                                                   rf".*\({code}\); the earlier checkpoints \(1\) are intact"):
        trainer.train()
    assert _intact(tmp_path) == [2]


def test_the_script_stops_with_one_line_and_a_failure_code_on_a_full_disk(small_disk, tmp_path):
    out = small_disk / "run"
    overrides = [*tiny_overrides(tmp_path / "data", out, steps=400), "checkpoint.interval=1",
                 "checkpoint.keep_last=1000", "eval.final=false", "eval.sweep.enabled=false"]
    done = subprocess.run([sys.executable, str(ROOT / "examples/sorl/train.py"), *overrides], cwd=ROOT,
                          env={**SCRIPT_ENV, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=600)
    assert done.returncode == 2, done.stderr[-3000:]
    assert "Traceback" not in done.stderr and "Bus error" not in done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1 and "not enough space to write the checkpoint" in lines[0], done.stderr[-3000:]
    assert _intact(out / "checkpoints")
    assert not (out / ".lock").read_text()  # the lock was released (flock) and its owner line cleared

"""A scheduler's signals and interrupts, sent for real: a stop signal ends a run at an update boundary with a last
checkpoint and the conventional exit code; an interrupt during a checkpoint write waits for the write; a diverged
state is never saved."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers import checkpointing_trainer
from tests.trainer.configs import ROOT, SCRIPT_ENV, tiny_overrides
from torchrl_sorl.algorithms import SORLTrainer
from torchrl_sorl.checkpoint import DivergedError, read_checkpoint, saved_steps


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")


def _interactive() -> None:
    """In the child before exec: SIGINT not ignored (an xdist worker's children inherit it ignored), so the
    child's Python installs its own Ctrl-C handler, as in a terminal."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _training_job(data_dir: Path, tmp_path: Path) -> tuple[subprocess.Popen, Path, Path]:
    """``examples/sorl/train.py`` on a long budget, started as in a terminal; returns once it has a checkpoint."""
    out = tmp_path / "run"
    overrides = [*tiny_overrides(data_dir, out, steps=100_000), "checkpoint.interval=50", f"hydra.run.dir={out}"]
    log = tmp_path / "train.log"
    with log.open("w") as output:
        job = subprocess.Popen([sys.executable, str(ROOT / "examples/sorl/train.py"), *overrides], cwd=ROOT,
                               env={**SCRIPT_ENV, "OMP_NUM_THREADS": "1"}, stdout=output, stderr=subprocess.STDOUT,
                               preexec_fn=_interactive)
    deadline = time.monotonic() + 180
    while not saved_steps(out / "checkpoints"):
        assert job.poll() is None, log.read_text()[-3000:]
        assert time.monotonic() < deadline, "no checkpoint within 180 s"
        time.sleep(0.05)
    return job, out, log


@pytest.mark.parametrize("sent", [signal.SIGTERM, signal.SIGUSR1, signal.SIGINT])
def test_a_stop_signal_writes_a_last_checkpoint_and_exits_with_its_code(data_dir, tmp_path, sent):
    """SIGTERM, SIGUSR1 and a Ctrl-C (SIGINT, exit 130) alike: the current update ends, a last checkpoint, the hint."""
    job, out, log = _training_job(data_dir, tmp_path)
    job.send_signal(sent)
    assert job.wait(timeout=120) == 128 + sent, log.read_text()[-3000:]
    stopped = re.search(rf"stopped at step (\d+) on {sent.name}; resume with resume=true", log.read_text())
    assert stopped, log.read_text()[-3000:]
    step = int(stopped.group(1))
    assert max(saved_steps(out / "checkpoints")) == step >= 50  # the last checkpoint is the stopped update's
    assert read_checkpoint(out / "checkpoints", ["trainer_state"])["trainer_state"]["_optim_count"] == step
    assert "Traceback" not in log.read_text()


def test_a_second_ctrl_c_stops_at_once_with_one_line_and_the_checkpoints_intact(data_dir, tmp_path):
    job, out, log = _training_job(data_dir, tmp_path)
    job.send_signal(signal.SIGINT)
    job.send_signal(signal.SIGINT)
    assert job.wait(timeout=120) == 130, log.read_text()[-3000:]
    text = log.read_text()
    assert "Traceback" not in text, text[-3000:]
    assert re.search(r"stopped (at once )?at step \d+ on (a second )?SIGINT; resume with resume=true", text), text[-3000:]
    newest = max(saved_steps(out / "checkpoints"))
    assert read_checkpoint(out / "checkpoints", ["trainer_state"])["trainer_state"]["_optim_count"] == newest
    assert not list((out / "checkpoints").glob(".checkpoint-*"))  # no half-written stage left behind


class _InterruptedWhileSaved:
    """A checkpoint component that sends the process SIGINT (for real) while its state is being written."""

    def state_dict(self) -> dict:
        os.kill(os.getpid(), signal.SIGINT)
        return {"sent": True}

    def load_state_dict(self, state: dict) -> None:
        pass


@pytest.fixture
def python_sigint_handler():
    """Python's own SIGINT handler, whatever this process inherited: a background job or a pytest-xdist worker
    starts with SIGINT ignored, and an ignored interrupt is (rightly) still ignored after the write."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.usefixtures("python_sigint_handler")
def test_an_interrupt_during_a_checkpoint_write_waits_for_the_write_then_surfaces_as_itself(tmp_path):
    trainer = checkpointing_trainer(tmp_path, 6)
    trainer.checkpoint.register("interrupter", _InterruptedWhileSaved())
    with pytest.raises(KeyboardInterrupt):
        trainer.train()
    assert list(saved_steps(tmp_path)) == [2]  # the write the signal landed in finished, and nothing after it
    assert read_checkpoint(tmp_path, ["interrupter"])["interrupter"] == {"sent": True}
    assert not list(tmp_path.glob(".checkpoint-*")) and trainer.completed_steps == 2


def _resumed_with_an_absurd_learning_rate(directory: Path, steps: int, **kwargs) -> SORLTrainer:
    trainer = checkpointing_trainer(directory, steps, **kwargs).load_from_file(directory)
    for optimizer in trainer.updater.optimizers.values():  # |w| grows about 100 per update: finite, diverged
        for group in optimizer.param_groups:
            group["lr"] = 100.0
    return trainer


def test_a_diverged_state_is_not_saved_and_the_last_good_checkpoint_is_named(tmp_path):
    checkpointing_trainer(tmp_path, 4).train()  # good checkpoints at 2 and 4
    with pytest.raises(DivergedError, match=r"norm grew from .* at update 6 .* the checkpoint of update 4 is the "
                                            r"last good one"):
        _resumed_with_an_absurd_learning_rate(tmp_path, 8).train()
    assert list(saved_steps(tmp_path)) == [2, 4]  # resume=true starts from the last good state
    with pytest.raises(ValueError, match="max_norm_growth must be > 1"):
        checkpointing_trainer(tmp_path / "other", 2, max_norm_growth=0.5)
    unguarded = tmp_path / "unguarded"
    checkpointing_trainer(unguarded, 4, max_norm_growth=None).train()
    _resumed_with_an_absurd_learning_rate(unguarded, 6, max_norm_growth=None).train()
    assert list(saved_steps(unguarded)) == [4, 6]

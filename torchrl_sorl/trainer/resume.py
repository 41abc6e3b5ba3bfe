"""Resume a run from its latest checkpoint (TorchRL's format, :mod:`torchrl_sorl.checkpoint`), saying what was
restored and what changed.

Every setting that differs from the checkpoint's config is either refused (it defines what the checkpoint
learned: :data:`FIXED`) or applied from now on and recorded: logged as a warning and appended to the
``"resumes"`` list that every later checkpoint carries (``{"step", "checkpoint", "changes": {key: [old, new]}}``).
The two settings a checkpoint also stores in its state, the optimisers' learning rate and the TD discount, are
written over the restored state so that the config, not the checkpoint, decides them.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchrl.objectives.common import LossModule

from torchrl_sorl.algorithms import SORLTrainer
from torchrl_sorl.checkpoint import CheckpointError, saved_steps, verify_checkpoint
from torchrl_sorl.trainer.config_schema import ConfigError, flatten
from torchrl_sorl.trainer.task_override import RENAMED

__all__ = ["FIXED", "ResumeError", "config_changes", "resume_run", "with_learning_rate"]

log = logging.getLogger(__name__)

#: Settings (a key, or a group ending in ".") that cannot change on resume.
FIXED = ("seed", "task.name", "network.", "loss.name", "loss.num_qvalue_nets", "loss.denoise_timesteps",
         "optim.optimizer_mode")
#: Where and how a run was started, not what it is.
IGNORED = ("resume", "overwrite", "output_dir")
#: Stands for a key that one of the two configs does not have.
ABSENT = "<absent>"
_NOTES = {
    "optim.lr": "the optimisers' learning rate is set to the new value",
    "loss.discount": "the TD discount is set to the new value",
}


class ResumeError(ConfigError):
    """A resume the run refuses: a changed setting that defines the run, or a step budget already passed."""


def config_changes(saved: Mapping[str, Any], current: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{"a.b": (saved value, current value)}`` for every setting that differs (:data:`ABSENT` if missing); a key
    saved under its old name (:data:`~torchrl_sorl.trainer.task_override.RENAMED`) is compared under its new one.

    >>> config_changes({"optim": {"lr": 1e-4}, "resume": False}, {"optim": {"lr": 1e-3}, "resume": True})
    {'optim.lr': (0.0001, 0.001)}
    """
    old, new = {RENAMED.get(k, k): v for k, v in flatten(saved).items()}, flatten(current)
    changes = {}
    for key in sorted(old.keys() | new.keys()):
        before, after = old.get(key, ABSENT), new.get(key, ABSENT)
        if key not in IGNORED and before != after:
            changes[key] = (before, after)
    return changes


def _is_fixed(key: str) -> bool:
    return any(key == fixed or (fixed.endswith(".") and key.startswith(fixed)) for fixed in FIXED)


def _check(changes: Mapping[str, tuple[Any, Any]], step: int, total: int, path: Path) -> None:
    # a fixed key absent from the checkpoint predates the setting: the run used the behaviour before it existed
    refused = [f"{key}: {old!r} in the checkpoint, {new!r} now" for key, (old, new) in changes.items()
               if _is_fixed(key) and old != ABSENT]
    if refused:
        raise ResumeError(
            f"refusing to resume {path}: these settings define the run and cannot change on resume "
            "(set them back, or start a new run in another output_dir):\n  " + "\n  ".join(refused)
        )
    if total < step:
        raise ResumeError(
            f"optim.gradient_steps={total}: the checkpoint {path} is already at step {step}; allowed: >= {step} "
            f"({step} evaluates without training)"
        )


def with_learning_rate(optimizer_state: Any, lr: float) -> Any:
    """A copy of a (nested) optimiser ``state_dict`` whose every param group has learning rate ``lr``.

    >>> import torch
    >>> opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1e-4)
    >>> with_learning_rate({"actor": opt.state_dict()}, 1e-3)["actor"]["param_groups"][0]["lr"]
    0.001
    """
    if not isinstance(optimizer_state, Mapping):
        return optimizer_state
    out = {key: with_learning_rate(value, lr) for key, value in optimizer_state.items()}
    if "param_groups" in optimizer_state:
        out["param_groups"] = [{**group, "lr": lr} for group in optimizer_state["param_groups"]]
    return out


def _config_buffers(loss: LossModule) -> dict[str, Any]:
    """The loss's buffers that hold settings rather than learned values (the value estimator's ``gamma``)."""
    return {key: value for key, value in loss.state_dict().items() if key.startswith("_value_estimator.")}


def resume_run(trainer: SORLTrainer, ckpt_dir: Path, cfg: Mapping[str, Any], identity: Mapping[str, Any]) -> list[dict]:
    """Restore the latest checkpoint of ``ckpt_dir`` into ``trainer`` (networks, targets, optimiser states,
    update count and global RNGs, :meth:`SORLTrainer.load_from_file`), after checking it is this run's.

    Returns the resume history to store in later checkpoints; ``[]`` without a checkpoint. Raises
    :class:`~torchrl_sorl.checkpoint.CheckpointMismatchError` for another run's checkpoint,
    :class:`~torchrl_sorl.checkpoint.CheckpointError` for a damaged one and :class:`ResumeError` for a refused
    change.

    Examples:
        >>> # resumes = resume_run(trainer, out_dir / "checkpoints", cfg, identity)
    """
    steps = saved_steps(ckpt_dir)
    if not steps:
        log.warning("resume=true but no checkpoint in %s: starting from scratch", ckpt_dir)
        return []
    step, latest = max(steps.items())
    state: dict[str, Any] = {}

    def check(stored: dict[str, Any]) -> None:  # before anything is restored
        missing = sorted({"config", "run"} - set(stored))
        if missing:
            raise CheckpointError(f"{latest} has no component(s) {missing} (it holds {sorted(stored)})")
        verify_checkpoint(stored["run"], identity, source=latest)
        state.update(stored, changes=config_changes(stored["config"], cfg))
        _check(state["changes"], step, int(cfg["optim"]["gradient_steps"]), latest)

    loss, updater = trainer.loss_module, trainer.updater
    settings = {key: value.clone() for key, value in _config_buffers(loss).items()}
    trainer.load_from_file(latest, check=check)
    changes = state["changes"]
    loss.load_state_dict(settings, strict=False)
    updater.load_state_dict(with_learning_rate(updater.state_dict(), float(cfg["optim"]["lr"])))
    for key, (old, new) in changes.items():
        log.warning("resume: %s changed from %r to %r: %s", key, old, new, _NOTES.get(key, "used from now on"))
    log.info("resumed from %s at step %d: restored networks, target networks, optimiser states and RNG states; "
             "%d setting(s) changed", latest, step, len(changes))
    if step == int(cfg["optim"]["gradient_steps"]):
        log.info("the checkpoint is already at optim.gradient_steps=%d: no training, evaluation only", step)
    record = {"step": step, "checkpoint": latest.name, "changes": {k: list(v) for k, v in changes.items()}}
    return [*state["run"].get("resumes", []), record]

"""Resume a run from its latest checkpoint (TorchRL's format, :mod:`torchrl_sorl.checkpoint`), saying what was
restored and what changed, on both entry scripts.

Every setting that differs from the checkpoint's config is either refused (it defines what the checkpoint
learned: :data:`FIXED`, :data:`NATIVE_FIXED` under the TorchRL-native names) or applied from now on and recorded:
logged as a warning and appended to the ``"resumes"`` list that every later checkpoint carries (``{"step",
"checkpoint", "changes": {key: [old, new]}}``). The two settings a checkpoint also stores in its state, the
optimisers' learning rate and the TD discount, stay those of the config
(:meth:`~torchrl_sorl.algorithms.SORLTrainer.load_from_file`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf
from torchrl.checkpoint import Checkpoint, resolve_checkpoint_path, resume_config
from torchrl.trainers import Trainer

from torchrl_sorl.algorithms import SORLTrainer
from torchrl_sorl.checkpoint import CheckpointError, read_checkpoint, saved_steps, verify_checkpoint
from torchrl_sorl.trainer.config_schema import ConfigError, flatten
from torchrl_sorl.trainer.native_config import NATIVE_KEYS
from torchrl_sorl.trainer.task_override import RENAMED

__all__ = ["FIXED", "NATIVE_FIXED", "ResumeError", "config_changes", "instantiate_sorl_trainer", "resume_run"]

log = logging.getLogger(__name__)

#: Settings (a key, or a group ending in ".") that cannot change on resume.
FIXED = ("seed", "task.name", "network.", "loss.name", "loss.num_qvalue_nets", "loss.denoise_timesteps",
         "optim.optimizer_mode")
#: :data:`FIXED` under the native door's names (:data:`~torchrl_sorl.trainer.native_config.NATIVE_KEYS`), and its
#: loss's kind, which it names by ``_target_``.
NATIVE_FIXED = (*(native for native, key in NATIVE_KEYS.items()
                  if any(key == f or (f.endswith(".") and key.startswith(f)) for f in FIXED)), "loss._target_")
#: Where and how a run was started, not what it is.
IGNORED = ("resume", "overwrite", "output_dir", "run_dir")  # the native door's run folder is run_dir
#: Stands for a key that one of the two configs does not have.
ABSENT = "<absent>"
_NOTES = {  # by the setting's last name: optim.lr here, optimizer.lr on the TorchRL-native path
    "lr": "the optimisers' learning rate is set to the new value",
    "discount": "the TD discount is set to the new value",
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


def _refuse_fixed(changes: Mapping[str, tuple[Any, Any]], fixed: Sequence[str], path: Path, where: str) -> None:
    # a fixed key absent from the checkpoint predates the setting: the run used the behaviour before it existed
    refused = [f"{key}: {old!r} in the checkpoint, {new!r} now" for key, (old, new) in changes.items()
               if old != ABSENT and any(key == f or (f.endswith(".") and key.startswith(f)) for f in fixed)]
    if refused:
        raise ResumeError(
            f"refusing to resume {path}: these settings define the run and cannot change on resume "
            f"(set them back, or start a new run in another {where}):\n  " + "\n  ".join(refused)
        )


def _refuse_passed_budget(total: int, step: int, key: str, path: Path) -> None:
    if total < step:
        raise ResumeError(f"{key}={total}: the checkpoint {path} is already at step {step}; allowed: >= {step} "
                          f"({step} evaluates without training)")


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
        _refuse_fixed(state["changes"], FIXED, latest, "output_dir")
        _refuse_passed_budget(int(cfg["optim"]["gradient_steps"]), step, "optim.gradient_steps", latest)

    try:
        trainer.load_from_file(latest, check=check)  # the Adam settings and discount stay the config's
    except CheckpointError as err:  # damaged (its digest fails): say which earlier one is intact, and how to go back
        try:
            read_checkpoint(latest)
        except CheckpointError:
            raise CheckpointError(f"{err} {_newest_intact(steps, step)}") from err
        raise
    if step == int(cfg["optim"]["gradient_steps"]):
        log.info("the checkpoint is already at optim.gradient_steps=%d: no training, evaluation only", step)
    return [*state["run"].get("resumes", []), _record(state["changes"], step, latest)]


def _newest_intact(steps: Mapping[int, Path], damaged: int) -> str:
    """Where a resume past the damaged checkpoint of step ``damaged`` can continue from: the newest intact earlier
    one of ``steps``, with what to do; or that there is none."""
    for step, path in sorted(steps.items(), reverse=True):
        if step < damaged:
            try:
                read_checkpoint(path)
            except CheckpointError:
                continue
            return (f"The newest intact checkpoint is {path.name} (step {step}): move {steps[damaged].name} out of "
                    f"{path.parent} and resume again to continue from it.")
    return "No earlier checkpoint there is intact."


def _record(changes: Mapping[str, tuple[Any, Any]], step: int, path: Path) -> dict[str, Any]:
    """Log each change and how it applies; the entry of the ``resumes`` list later checkpoints carry."""
    for key, (old, new) in changes.items():
        log.warning("resume: %s changed from %r to %r: %s", key, old, new,
                    _NOTES.get(key.rpartition(".")[2], "used from now on"))
    log.info("resumed from %s at step %d: restored networks, target networks, optimiser states and RNG states; "
             "%d setting(s) changed", path, step, len(changes))
    return {"step": step, "checkpoint": path.name, "changes": {k: list(v) for k, v in changes.items()}}


def instantiate_sorl_trainer(cfg: DictConfig, overrides: Sequence[str] | None = None) -> Trainer:
    """TorchRL's :func:`~torchrl.trainers.algorithms.configs.instantiate_trainer` (``cfg.resume``: a checkpoint,
    or a checkpoints directory, to continue) with :func:`resume_run`'s checks, for
    ``examples/torchrl_native/train_sorl.py``: the checkpoint's saved config with this run's ``overrides``
    (TorchRL's :func:`~torchrl.checkpoint.resume_config`) against the saved one. A change to a setting of
    :data:`NATIVE_FIXED` is refused before anything is built, and so is a ``trainer.gradient_steps`` below the
    checkpoint's step once it is restored (an offline-only ``SORLTrainer``); every other change is logged and
    recorded in the ``resumes`` component that every later checkpoint carries.

    >>> # trainer = instantiate_sorl_trainer(cfg)  # without cfg.resume: instantiate_trainer(cfg)
    """
    # imported here: it registers TorchRL's config groups (checkpoint, logger, ...), which would take over
    # examples/sorl's keys of those names in any process that imports this module
    from torchrl.trainers.algorithms.configs import instantiate_trainer

    resume = cfg.get("resume")
    if resume in (None, ""):
        return instantiate_trainer(cfg, overrides=overrides)
    path = resolve_checkpoint_path(Path(to_absolute_path(str(resume))))
    steps = saved_steps(path.parent)
    own = next((step for step, saved in steps.items() if saved.resolve() == path.resolve()), None)
    newer = [saved.name for step, saved in steps.items() if own is not None and step > own]
    if newer:  # TorchRL's rotation keeps the highest steps: this run's saves would go, and the old branch stay
        raise ResumeError(f"resume={str(resume)!r}: {path.name} is not the newest checkpoint in {path.parent} "
                          f"({', '.join(newer)} are newer). Checkpoint rotation keeps the highest steps, so this "
                          "run's saves would be deleted and a later resume of the folder would continue the newer "
                          "run. Move the newer checkpoints out of the folder first, or resume the newest.")
    saved = Checkpoint.read_component(path, "config", default=None)
    changes = {}
    if saved is not None:  # without it TorchRL warns and runs the current config as is
        merged = OmegaConf.to_container(resume_config(cfg, path, overrides=overrides), resolve=False)
        changes = config_changes(saved, merged)
        _refuse_fixed(changes, NATIVE_FIXED, path, "run_dir")
    trainer = instantiate_trainer(cfg, overrides=overrides)
    step = trainer.completed_steps
    if isinstance(trainer, SORLTrainer) and not trainer.total_frames:  # offline only: the budget is the updates
        try:
            _refuse_passed_budget(trainer.offline_steps, step, "trainer.gradient_steps", path)
        except ResumeError:
            trainer.shutdown()
            raise
    history = Checkpoint.read_component(path, "resumes", default=[])
    if trainer.checkpoint is not None:
        trainer.checkpoint.register("resumes", [*history, _record(changes, step, path)])
    return trainer

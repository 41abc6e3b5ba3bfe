"""A run owns its output directory: a lock against a second trainer, and no silent reuse of another run's files.

``<output_dir>/.lock`` is held with ``flock`` for the whole run (the kernel releases it when the process dies,
so a killed run never leaves a stale lock). A directory that already holds checkpoints is refused unless
the run resumes them (``resume=true``) or replaces them (``overwrite=true``, which deletes them first, and the
earlier run's report, logs and videos, ``RUN_PRODUCTS``). The
staging directories of a write that a kill interrupted are removed. A Hydra multirun whose job folders do not
name every key it sweeps is refused before any job starts (:func:`shared_job_folder_problem`): its jobs would
share one folder.
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
import shutil
import socket
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

from torchrl_sorl.checkpoint import saved_steps
from torchrl_sorl.trainer.config_schema import ConfigError

try:
    import fcntl
except ImportError:  # Windows: no flock
    fcntl = None

__all__ = ["OutputDirectoryError", "own_output_dir", "refuse_shared_job_folders", "shared_job_folder_problem"]

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"
#: What a run writes beside its checkpoints; ``overwrite=true`` removes an earlier run's along with them.
RUN_PRODUCTS = ("scaling", "logs", "videos")
#: Keys that change ``${task.name}`` (the task groups; ``task=`` is expanded to ``ogbench`` + ``task_id`` first).
TASK_KEYS = ("ogbench", "task_id", "task", "task.name")
#: Parts of a folder pattern that differ for every job whatever it sweeps.
PER_JOB = ("hydra.job.num", "hydra.job.override_dirname", "hydra:job.num", "hydra:job.override_dirname")


class OutputDirectoryError(ConfigError):
    """An output directory this run may not use: locked by another trainer, or holding another run's checkpoints."""


@contextlib.contextmanager
def _locked(out_dir: Path) -> Iterator[None]:
    path = out_dir / LOCK_NAME
    if fcntl is None:
        log.warning("no flock on this platform: %s is not protected against a second trainer", out_dir)
        yield
        return
    with open(path, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            owner = handle.read().strip() or "unknown process"
            raise OutputDirectoryError(
                f"output_dir={str(out_dir)!r} is in use by another trainer ({owner}); wait for it to finish or "
                "choose another output_dir"
            ) from None
        handle.seek(0)
        handle.truncate()
        started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        handle.write(f"pid {os.getpid()} on {socket.gethostname()}, started {started}\n")
        handle.flush()
        try:
            yield
        finally:
            handle.truncate(0)
            fcntl.flock(handle, fcntl.LOCK_UN)


def _claim_checkpoints(ckpt_dir: Path, *, resume: bool, overwrite: bool) -> None:
    existing = list(saved_steps(ckpt_dir).values())
    if existing and not resume:
        if not overwrite:
            raise OutputDirectoryError(
                f"output_dir={str(ckpt_dir.parent)!r} holds {len(existing)} checkpoint(s) of another run (latest: "
                f"{existing[-1].name}); set resume=true to continue that run, overwrite=true to "
                "delete them and start over, or choose another output_dir"
            )
        log.warning("overwrite=true: deleting %d checkpoint(s) of the previous run in %s: %s",
                    len(existing), ckpt_dir, ", ".join(p.name for p in existing))
        for path in existing:
            shutil.rmtree(path)
    if overwrite and not resume:  # the earlier run's report, logs and videos would sit beside this run's checkpoints
        for product in (p for p in (ckpt_dir.parent / name for name in RUN_PRODUCTS) if p.exists()):
            log.warning("overwrite=true: deleting the previous run's %s", product)
            shutil.rmtree(product)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    for stage in ckpt_dir.glob(".checkpoint-*"):  # TorchRL's staging (or deleting) of an interrupted write
        shutil.rmtree(stage, ignore_errors=True)
    with tempfile.TemporaryFile(dir=ckpt_dir, prefix=".probe-"):
        pass  # the checkpoint directory takes files now, not only at the first save


@contextlib.contextmanager
def own_output_dir(out_dir: Path, *, resume: bool, overwrite: bool, checkpoints: str = "checkpoints") -> Iterator[Path]:
    """Lock ``out_dir`` for this run and make sure its checkpoints (``out_dir / checkpoints``) are this run's;
    yields the checkpoint dir. Both entry scripts call it (``examples/sorl/train.py`` through ``train``).

    Examples:
        >>> import tempfile
        >>> with own_output_dir(Path(tempfile.mkdtemp()), resume=False, overwrite=False) as ckpt_dir:
        ...     ckpt_dir.name
        'checkpoints'
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with _locked(out_dir):
        ckpt_dir = out_dir / checkpoints
        _claim_checkpoints(ckpt_dir, resume=resume, overwrite=overwrite)
        yield ckpt_dir


def shared_job_folder_problem(folder: str, setting: str, sweep_overrides: Sequence[str],
                              sweeper_params: Mapping[str, str]) -> str | None:
    """Why the jobs of a Hydra multirun would share a folder, or ``None``: a key the sweep varies (a sweep in
    ``sweep_overrides``, its command line as ``multirun.yaml`` records it, or in ``sweeper_params``) that the
    jobs' unresolved folder pattern ``folder`` (set by ``setting``) does not name. Sharing one, the second job
    would be refused, or with ``resume=true`` (``+sweep=paper``) continue the first one's checkpoint.

    Examples:
        >>> folder = "multirun/${task.name}/seed${seed}"
        >>> print(shared_job_folder_problem(folder, "hydra.sweep.subdir", ["seed=0,1", "task_id=1,2"], {}))
        None
        >>> shared_job_folder_problem(folder, "hydra.sweep.subdir", ["loss.q_loss_coef=1,10"], {})[:45]
        'the multirun sweeps loss.q_loss_coef, but its'
    """
    if any(part in folder for part in PER_JOB):
        return None
    from hydra.core.override_parser.overrides_parser import OverridesParser

    given = [*sweep_overrides, *(f"{key}={value}" for key, value in sweeper_params.items())]
    swept = dict.fromkeys(o.key_or_group for o in OverridesParser.create().parse_overrides(given)
                          if o.is_sweep_override())
    unnamed = [key for key in swept if "${" + key + "}" not in folder
               and not (key in TASK_KEYS and "${task.name}" in folder)]
    if not unnamed:
        return None
    parts = "/".join(f"{key.split('.')[-1]}${{{key}}}" for key in unnamed)
    return (f"the multirun sweeps {', '.join(unnamed)}, but its job folders ({folder!r}) do not name it, so jobs "
            f"would share one folder (the second refused, or with resume=true continuing the first one's "
            f"checkpoint); add it to {setting}, e.g. as a folder level '{parts}'")


def _records_this_job(recorded: Sequence[str], job: Sequence[str]) -> bool:
    """Whether a sweep's recorded command line could have launched a job with overrides ``job``: each fixed
    override is among the job's, each swept key is set by it."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    keys = {item.partition("=")[0].lstrip("+~") for item in job}
    return all(o.key_or_group in keys if o.is_sweep_override() else o.input_line in job
               for o in OverridesParser.create().parse_overrides(list(recorded)))


def refuse_shared_job_folders(folder: str, setting: str) -> None:
    """In one job of a Hydra multirun: raise :class:`OutputDirectoryError` when the sweep's jobs would share a
    folder (:func:`shared_job_folder_problem`, reading the sweep's ``multirun.yaml`` and its sweeper params); nothing
    outside a multirun. Called before the job reads any data. A ``multirun.yaml`` that is not this sweep's (an
    earlier one in a folder this job's task shares; the sweep's own is under the first task's folder when the
    sweep folder names the task) is not read: the sweep's first jobs check it."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from omegaconf import OmegaConf

    hydra_cfg = HydraConfig.get()
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return
    recorded = Path(hydra_cfg.sweep.dir) / "multirun.yaml"
    overrides = list(OmegaConf.load(recorded).hydra.overrides.task) if recorded.is_file() else []
    if not _records_this_job(overrides, list(hydra_cfg.overrides.task)):
        overrides = []
    params = hydra_cfg.sweeper.get("params")
    params = OmegaConf.to_container(params) if params is not None else {}
    problem = shared_job_folder_problem(folder, setting, list(overrides), {k: str(v) for k, v in params.items()})
    if problem:
        raise OutputDirectoryError(problem)

"""The jobs of a Hydra sweep of ``examples/sorl/train.py``: which finished, stopped part-way, failed or never ran.

Every job directory under a sweep holds ``.hydra/config.yaml`` and ``.hydra/overrides.yaml`` (Hydra writes them
when the job starts). A job is *finished* when its scaling report ``scaling/scaling.csv`` exists and its latest
checkpoint is at the config's ``optim.gradient_steps`` (a job relaunched for more updates is not finished while
its earlier report is still there), *unfinished* when it has step checkpoints otherwise (stopped, pre-empted, or
still running), *failed* when it has neither. The jobs the sweep asked for come from ``multirun.yaml`` at the sweep's root (its sweeper parameters
and command-line overrides, expanded as Hydra's basic sweeper expands them); a job with no directory whose
overrides match is *missing* (never started). SORL: Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from torchrl_sorl.checkpoint import saved_steps

__all__ = ["FAILED", "FINISHED", "MISSING", "UNFINISHED", "Run", "expected_jobs", "find_runs"]

log = logging.getLogger(__name__)

FINISHED, UNFINISHED, FAILED, MISSING = "finished", "unfinished", "failed", "missing"
SCALING_CSV = Path("scaling") / "scaling.csv"


@dataclass(frozen=True)
class Run:
    """One job of a sweep. ``overrides``: its command-line overrides; ``directory`` and ``config`` (the job's
    ``.hydra/config.yaml``, unresolved) are ``None`` for a missing job; ``step``: the latest checkpoint's step."""

    overrides: tuple[str, ...]
    status: str
    directory: Path | None = None
    config: Any = field(default=None, compare=False, repr=False)
    step: int | None = None

    @property
    def environment(self) -> str | None:
        """The OGBench environment (``conf/ogbench/`` name, e.g. ``cube-single-play``), from the task name or,
        for a missing job, its ``ogbench=`` override."""
        if self.config is None:
            return self.override("ogbench")
        from torchrl_sorl.data import OGBenchName

        return OGBenchName.parse(str(self.config.task.name)).dataset.rsplit("-", 1)[0]

    @property
    def task_id(self) -> int | None:
        """The task number, from the config or, for a missing job, its ``task_id=`` override."""
        value = self.override("task_id") if self.config is None else self.config.task_id
        return None if value is None else int(value)

    @property
    def seed(self) -> int | None:
        """The seed, from the config or, for a missing job, its ``seed=`` override."""
        value = self.override("seed") if self.config is None else self.config.seed
        return None if value is None else int(value)

    def override(self, key: str) -> str | None:
        """The value this job's overrides give ``key`` (``None`` if they do not set it).

        >>> Run(("ogbench=scene-play", "seed=3"), MISSING).override("seed")
        '3'
        """
        for item in self.overrides:
            name, _, value = item.partition("=")
            if name.lstrip("+~") == key:
                return value
        return None


def expected_jobs(multirun_yaml: str | Path) -> list[tuple[str, ...]]:
    """Every job's overrides that the sweep recorded in ``multirun_yaml`` asks for, in launch order.

    Raises ``ValueError`` for a sweeper other than Hydra's basic one (its jobs are not a fixed grid).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "multirun.yaml"
        >>> _ = path.write_text("hydra: {sweeper: {_target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper,"
        ...                     " params: {seed: 'range(2)'}}, overrides: {task: ['task_id=1,2', 'seed=0,5']}}")
        >>> expected_jobs(path)
        [('seed=0', 'task_id=1'), ('seed=0', 'task_id=2'), ('seed=5', 'task_id=1'), ('seed=5', 'task_id=2')]
    """
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    hydra = OmegaConf.load(multirun_yaml).hydra
    target = OmegaConf.select(hydra, "sweeper._target_", default="")
    if not str(target).endswith("BasicSweeper"):
        raise ValueError(f"{multirun_yaml}: sweeper {target!r} is not Hydra's basic sweeper; its jobs are not a grid")
    params = OmegaConf.to_container(hydra.sweeper.get("params") or {})
    arguments = [f"{key}={value}" for key, value in params.items()] + list(hydra.overrides.task)
    overrides = OverridesParser.create().parse_overrides(arguments)
    (jobs,) = BasicSweeper.split_arguments(overrides, max_batch_size=None)
    return [tuple(job) for job in jobs]


def _job(directory: Path) -> Run:
    config = OmegaConf.load(directory / ".hydra" / "config.yaml")
    overrides = tuple(OmegaConf.load(directory / ".hydra" / "overrides.yaml"))
    steps = saved_steps(directory / "checkpoints")
    step = max(steps) if steps else None
    total = OmegaConf.select(config, "optim.gradient_steps", default=None)
    if (directory / SCALING_CSV).is_file() and (step is None or total is None or step == total):
        return Run(overrides, FINISHED, directory, config, step=step)
    return Run(overrides, FAILED if step is None else UNFINISHED, directory, config, step=step)


def find_runs(sweep_dir: str | Path) -> list[Run]:
    """Every job under ``sweep_dir`` (any depth), then the jobs of its ``multirun.yaml`` that have no directory.

    Examples:
        >>> import tempfile
        >>> find_runs(tempfile.mkdtemp())
        []
    """
    sweep_dir = Path(sweep_dir)
    runs = [_job(path.parent.parent) for path in sorted(sweep_dir.rglob(".hydra/config.yaml"))]
    multirun = sweep_dir / "multirun.yaml"
    if multirun.is_file():
        try:
            expected = expected_jobs(multirun)
        except ValueError as err:
            log.warning("%s: missing jobs are not listed", err)
            expected = []
        seen = {frozenset(run.overrides) for run in runs}
        runs += [Run(job, MISSING) for job in expected if frozenset(job) not in seen]
    return runs

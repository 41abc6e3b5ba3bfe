"""Train SORL with TorchRL's trainer and configs (``loss=sorl trainer=sorl``); ``resume=<checkpoints dir>`` continues.

    python examples/torchrl_native/train_sorl.py                     # the embedded default, as examples/sorl/train.py
    python examples/torchrl_native/train_sorl.py task=cube-single-play-singletask-task2 trainer.seed=3
    python examples/torchrl_native/train_sorl.py trainer.gradient_steps=20000 trainer.total_frames=10000
    python examples/torchrl_native/train_sorl.py --config-name fql     # FQL: TorchRL's loss=fql trainer=fql
                                                 # (TorchRL's names: loss.gamma, trainer.offline_steps)

``task=<OGBench task>`` (default: the embedded default) gives the run that task's settings from the one config tree
``conf/`` (``torchrl_sorl.trainer.native_config.native_command_line``: the same network, loss coefficients, discount,
lr, budget and evaluation as ``examples/sorl/train.py task=<task>``), before the command line's own overrides.
Every SORL setting is checked before any data is read (``validate_native_config``); a bad one prints all
problems by key and exits with status 2, as does a ``run_dir`` that another trainer holds or whose checkpoints
belong to another run (``resume=`` continues them, ``overwrite=true`` deletes them first). On resume, a changed
setting that defines the run (``trainer.seed``, the networks, ...) is refused the same way; any other is applied,
logged and recorded in the checkpoints (``torchrl_sorl.trainer.resume``).
"""
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from hydra.utils import to_absolute_path
from omegaconf import OmegaConf
from torchrl.checkpoint import resolve_checkpoint_path

import torchrl_sorl.trainer.torchrl_configs  # noqa: F401  (registers loss=sorl, trainer=sorl, env/replay_buffer=ogbench, model=fql_*)
from torchrl_sorl.interrupts import stop_requested_by_signal
from torchrl_sorl.trainer.config_schema import ConfigError
from torchrl_sorl.trainer.loop import USER_ERRORS
from torchrl_sorl.trainer.native_config import native_command_parts, validate_native_config
from torchrl_sorl.trainer.resume import instantiate_sorl_trainer
from torchrl_sorl.trainer.run_dir import own_output_dir, refuse_shared_job_folders

_OWN_KEYS: set[str] = set()  # the keys of the command line's own overrides (native_command_parts), not the task's


def _resumed_rotation(resume: str) -> Path:
    """The checkpoints folder a ``resume=`` continues (a missing one is a config error, not a traceback)."""
    try:
        return resolve_checkpoint_path(Path(to_absolute_path(str(resume)))).parent
    except FileNotFoundError as err:
        raise ConfigError(f"resume={resume!r}: {err}") from None


@hydra.main(config_path="config", config_name="config", version_base="1.3")
def main(cfg) -> None:
    try:
        validate_native_config(cfg)
        checkpoints = Path(cfg.checkpoint_rotation.directory)
        if cfg.resume is not None:  # TorchRL continues the resumed run's rotation: the folder this run owns
            checkpoints = _resumed_rotation(cfg.resume)
        refuse_shared_job_folders(OmegaConf.to_container(cfg, resolve=False)["run_dir"], "run_dir")
        # the run owns its directory: a lock, and another run's checkpoints refused unless resume= or overwrite=true
        with own_output_dir(checkpoints.parent, resume=cfg.resume is not None, overwrite=cfg.overwrite,
                            checkpoints=checkpoints.name):
            # resume=: the checkpoint's saved config with the command line's own overrides only (not the task's
            # settings injected before them, which would override the saved ones); changes checked and recorded
            own = None if cfg.resume is None else [  # this job's values of the command line's own keys
                o for o in HydraConfig.get().overrides.task if o.partition("=")[0].lstrip("+~") in _OWN_KEYS]
            trainer = instantiate_sorl_trainer(cfg, overrides=own)
            # SIGTERM / SIGUSR1 / Ctrl-C: stop at the next update, write a last checkpoint, exit 128 + the signal
            with stop_requested_by_signal(trainer, f"resume={checkpoints}"):
                trainer.train()
    except USER_ERRORS as err:  # a bad setting, or a checkpoint that cannot be read or written
        if HydraConfig.get().mode == RunMode.MULTIRUN:  # fail this job only
            raise
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    try:  # task=<OGBench task> -> that task's settings from conf/, before the command line's own overrides
        flags, injected, own = native_command_parts(sys.argv[1:])
        sys.argv[1:] = [*flags, *injected, *own]
        _OWN_KEYS.update(o.partition("=")[0].lstrip("+~") for o in own)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    main()

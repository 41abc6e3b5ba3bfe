"""The offline SORL (or, with ``loss=fql``, FQL) run behind ``examples/sorl/train.py``, on TorchRL's trainer.

dataset -> replay buffer -> loss -> optimisers -> checkpoint; actor -> OGBench env -> evaluation. What depends on
the method (loss, updater, acting policy) comes from :mod:`torchrl_sorl.methods` and
:mod:`torchrl_sorl.acting`. The updates
run in :class:`~torchrl_sorl.algorithms.SORLTrainer` (TorchRL's offline-to-online trainer) with SORL's hooks
(validation losses, evaluation at every M) and this module's own around it: whole-config validation, the run
directory, checkpoints with identity checks and exact resume, the M x N sweep. Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import contextlib
import logging
import random
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.checkpoint import Checkpoint, CheckpointRotation
from torchrl.objectives.common import LossModule
from torchrl.record.loggers import Logger, generate_exp_name, get_logger

from torchrl_sorl.acting import acting_policy, as_list, policy_maker
from torchrl_sorl.algorithms import SORLEvaluationHook, SORLTrainer, SORLValidationHook
from torchrl_sorl.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    dataset_fingerprint,
)
from torchrl_sorl.evaluation import record_video
from torchrl_sorl.interrupts import interrupts_kept, stop_requested_by_signal
from torchrl_sorl.methods import method_name, method_named, method_of
from torchrl_sorl.modules.adaptive import step_entry
from torchrl_sorl.scaling import run_scaling_sweep, write_scaling_report
from torchrl_sorl.trainer.builders import (
    check_dataset_matches_env,
    load_task_dataset,
    load_validation_dataset,
    make_task_env,
)
from torchrl_sorl.trainer.config_schema import ConfigError, validate_train_config
from torchrl_sorl.trainer.resume import resume_run
from torchrl_sorl.trainer.run_dir import own_output_dir

__all__ = ["USER_ERRORS", "exit_on_user_error", "run_identity", "scaling_sweep", "train"]

log = logging.getLogger(__name__)

#: Errors caused by the config, the output directory, or a checkpoint file (another run's, or damaged): the
#: scripts print their message and exit with status 2 instead of a traceback.
USER_ERRORS = (ConfigError, CheckpointError, CheckpointMismatchError)


@contextlib.contextmanager
def exit_on_user_error(reraise: bool = False) -> Iterator[None]:
    """A config or checkpoint error (``USER_ERRORS``) ends an entry script with ``error: <message>`` on stderr
    and exit code 2: the message says what to change, a traceback would only hide it. ``reraise=True`` (one job of
    a Hydra multirun, whose launcher runs the others) logs it and raises it instead.

    Examples:
        >>> with exit_on_user_error():
        ...     pass
    """
    try:
        yield
    except USER_ERRORS as err:
        if reraise:
            log.error("%s", err)
            raise
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def run_identity(cfg: Mapping[str, Any], data_fingerprint: str) -> dict[str, Any]:
    """What a checkpoint must match to be resumed: task and dataset (the networks' shapes are checked against
    the saved networks themselves, :meth:`SORLTrainer.load_from_file`, for every caller)."""
    return {"task": cfg["task"]["name"], "dataset_fingerprint": data_fingerprint}


def _make_logger(cfg: Mapping[str, Any], out_dir: Path) -> Logger | None:
    backend = cfg["logger"]["backend"]
    if not backend:
        return None
    exp_name = cfg["logger"].get("exp_name") or generate_exp_name(method_name(cfg["loss"]).upper(),
                                                                    cfg["task"]["name"])
    kwargs = {"project": cfg["logger"]["project_name"]} if backend == "wandb" else {}
    return get_logger(backend, logger_name=str(out_dir / "logs"), experiment_name=exp_name, **kwargs)


def _eval_settings(cfg_eval: Mapping[str, Any]) -> dict[str, Any]:
    return {"num_steps": [step_entry(m) for m in as_list(cfg_eval["num_steps"])], "num_samples": int(cfg_eval["num_samples"]),
            "num_episodes": int(cfg_eval["num_episodes"])}


def train(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """Train SORL (or FQL) offline on ``cfg.task``'s dataset, evaluate in its OGBench env, write the scaling report.

    ``cfg`` is the resolved Hydra config as plain containers (see ``conf/config.yaml``), validated in full
    before anything is loaded or generated; the run then owns ``cfg.output_dir`` (see ``docs/validation.md``).
    Returns a summary with the final evaluation, the last validation losses, the sweep rows and the output paths.
    """
    validate_train_config(cfg)
    out_dir = Path(cfg["output_dir"])
    with own_output_dir(out_dir, resume=bool(cfg["resume"]), overwrite=bool(cfg["overwrite"])) as ckpt_dir, \
            interrupts_kept():  # also around the final sweep, outside trainer.train(): a pre-empted job is requeued
        return _train(cfg, out_dir, ckpt_dir)


def _train(cfg: Mapping[str, Any], out_dir: Path, ckpt_dir: Path) -> dict[str, Any]:
    seed = int(cfg["seed"])
    device = torch.device(cfg["device"])
    optim = cfg["optim"]

    storage = cfg["replay_buffer"]["storage"]
    buffer_options = {"batch_size": int(optim["batch_size"]), "storage": storage,
                      "device": device if storage == "device" else None}
    buffer = load_task_dataset(cfg["task"], **buffer_options)
    val_every = int(cfg["logger"]["validation_interval"])
    val_buffer = None if val_every == 0 else load_validation_dataset(cfg["task"], **buffer_options)
    data = buffer[:]
    fingerprint = dataset_fingerprint(data, sample_rows=cfg["checkpoint"].get("fingerprint_rows"))
    env = make_task_env(cfg["task"], num_envs=int(cfg["eval"]["num_envs"]), seed=seed)
    check_dataset_matches_env(data, env, cfg["task"])
    if int(optim["batch_size"]) > len(buffer):
        log.warning("optim.batch_size=%d exceeds the dataset's %d transitions: batches repeat transitions",
                    int(optim["batch_size"]), len(buffer))
    obs_dim = env.observation_spec_unbatched["observation"].shape[-1]
    # the run's randomness starts here, whether the data was generated (which draws from numpy's) or cached
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (the global generators, saved in every checkpoint)
    torch.manual_seed(seed)
    method = method_named(method_name(cfg["loss"]))
    loss = method.build_loss(obs_dim, env.action_spec_unbatched, cfg["network"], cfg["loss"]).to(device)
    updater = method.make_updater(loss, optim, cfg["compile"])
    identity = run_identity(cfg, fingerprint)

    logger = _make_logger(cfg, out_dir)
    total = int(optim["gradient_steps"])
    checkpoint, interval = Checkpoint(), int(cfg["checkpoint"]["interval"])
    trainer = SORLTrainer(
        loss_module=loss, replay_buffer=buffer, offline_steps=total, updater=updater, device=device, logger=logger,
        log_interval=int(cfg["logger"]["log_interval"]), progress_bar=bool(cfg["logger"].get("progress", True)),
        checkpoint=checkpoint, checkpoint_rotation=CheckpointRotation(ckpt_dir, keep_last=int(cfg["checkpoint"]["keep_last"])),
        save_trainer_interval=interval if interval > 0 else total + 1,  # and always at the last update
    )
    resumes = resume_run(trainer, ckpt_dir, cfg, identity) if cfg["resume"] else []
    # registered after the restore, which would otherwise read the checkpoint's config into them
    checkpoint.register("config", dict(cfg))
    checkpoint.register("run", {**identity, "resumes": resumes})
    validation = None
    if val_buffer is not None:
        validation = SORLValidationHook(val_buffer, interval=val_every, seed=seed)
        validation.register(trainer)
    evaluation = SORLEvaluationHook(env, interval=int(cfg["eval"]["interval"]), final=bool(cfg["eval"]["final"]),
                                    seed=seed, **_eval_settings(cfg["eval"]))
    evaluation.register(trainer)
    with stop_requested_by_signal(trainer, "resume=true"):  # SIGTERM: a last checkpoint, then exit 143
        trainer.train()  # a finished run resumed: no update, the final evaluation only
    summary: dict[str, Any] = {"step": total, "output_dir": str(out_dir), "eval": evaluation.last,
                               "validation": {} if validation is None else validation.last}
    if cfg["eval"].get("video", False):
        summary["video"] = _video(loss, cfg, out_dir / "videos" / f"step_{total}.gif", seed)
    sweep = cfg["eval"]["sweep"]
    if sweep["enabled"]:
        summary["sweep"], summary["report"] = scaling_sweep(loss, env, sweep, seed, out_dir / "scaling", cfg["task"]["name"])
    env.close()
    return summary


def _video(loss: LossModule, cfg: Mapping[str, Any], path: Path, seed: int) -> Path:
    """One evaluation episode of the configured policy as a GIF (needs ``MUJOCO_GL=egl`` without a display)."""
    render_env = make_task_env(cfg["task"], render=True, seed=seed)
    num_steps = step_entry(as_list(cfg["eval"]["num_steps"])[-1])
    with acting_policy(loss, num_steps, int(cfg["eval"]["num_samples"])) as policy:
        written = record_video(policy, render_env, path, seed=seed, max_steps=int(cfg["eval"]["video_max_steps"]))
    render_env.close()
    return written


def _num_critics(loss: LossModule) -> int | None:
    """The Q ensemble's members (its stacked parameters' leading size; both methods' losses hold them)."""
    params = getattr(loss, "qvalue_network_params", None)
    return None if params is None else int(params.batch_size[0])


def scaling_sweep(loss: LossModule, env, sweep: Mapping[str, Any], seed: int, out_dir: Path,
                  task: str) -> tuple[list[dict], dict[str, Path]]:
    """Steps x best-of-N sweep of the trained policy on ``task``; CSV, markdown table and plots in ``out_dir``.
    ``sweep.num_steps`` may hold adaptive rules (``adaptive:<rule>:<tol>``, evaluated at N = 1)."""
    with policy_maker(loss, sweep["verifier"]) as make:  # a SORL actor's training step count is restored after
        rows = run_scaling_sweep(
            make, env,
            num_steps=list(sweep["num_steps"]), num_samples=[int(n) for n in sweep["num_samples"]],
            num_episodes=int(sweep["num_episodes"]), seed=seed,
            extra={"task": task, **method_of(loss).settings(loss), "verifier": sweep["verifier"]},
            num_critics=_num_critics(loss),
        )
    report = write_scaling_report(rows, out_dir, title=f"{method_of(loss).name.upper()} on {task}")
    return rows, report

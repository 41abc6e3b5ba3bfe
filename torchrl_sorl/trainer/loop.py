"""The offline training loop behind ``examples/sorl/train.py``: SORL, or FQL with ``loss=fql``.

dataset -> replay buffer -> loss -> optimisers -> checkpoint; actor -> OGBench env -> evaluation. What depends on
the method (loss, updater, acting policy) comes from :mod:`torchrl_sorl.trainer.methods`.
Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torchrl.objectives.common import LossModule
from torchrl.record.loggers import Logger, generate_exp_name, get_logger
from tqdm import tqdm

from torchrl_sorl.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    capture_rng_state,
    check_finite,
    checkpoint_path,
    dataset_fingerprint,
    parameter_shapes,
    rotate_checkpoints,
    save_checkpoint,
)
from torchrl_sorl.evaluation import evaluate_policy, make_ogbench_env, record_video
from torchrl_sorl.scaling import run_scaling_sweep, write_scaling_report
from torchrl_sorl.trainer.builders import (
    check_dataset_matches_env,
    load_task_dataset,
    load_validation_dataset,
)
from torchrl_sorl.trainer.config_schema import ConfigError, validate_train_config
from torchrl_sorl.trainer.methods import (
    acting_policy,
    build_method_loss,
    build_updater,
    make_policy,
    method_name,
    policy_maker,
    sweep_extra,
)
from torchrl_sorl.trainer.resume import resume_run
from torchrl_sorl.trainer.run_dir import own_output_dir
from torchrl_sorl.trainer.validation import validation_losses

__all__ = ["USER_ERRORS", "acting_policy", "evaluate_steps", "make_policy", "run_identity", "scaling_sweep", "train"]

log = logging.getLogger(__name__)

#: Errors caused by the config, the output directory, or a checkpoint file (another run's, or damaged): the
#: scripts print their message and exit with status 2 instead of a traceback.
USER_ERRORS = (ConfigError, CheckpointError, CheckpointMismatchError)


def run_identity(cfg: Mapping[str, Any], loss: LossModule, data_fingerprint: str) -> dict[str, Any]:
    """What a checkpoint must match to be resumed or evaluated: task, dataset and parameter shapes."""
    return {
        "task": cfg["task"]["name"],
        "dataset_fingerprint": data_fingerprint,
        "parameter_shapes": parameter_shapes({"loss": loss}),
    }


def _make_logger(cfg: Mapping[str, Any], out_dir: Path) -> Logger | None:
    backend = cfg["logger"]["backend"]
    if not backend:
        return None
    exp_name = cfg["logger"].get("exp_name") or generate_exp_name(method_name(cfg["loss"]).upper(), cfg["task"]["name"])
    kwargs = {"project": cfg["logger"]["project_name"]} if backend == "wandb" else {}
    return get_logger(backend, logger_name=str(out_dir / "logs"), experiment_name=exp_name, **kwargs)


def _log(logger: Logger | None, metrics: Mapping[str, float], step: int) -> None:
    if logger is not None:
        for name, value in metrics.items():
            logger.log_scalar(name, float(value), step=step)


def evaluate_steps(loss: LossModule, env, cfg_eval: Mapping[str, Any], seed: int) -> dict[str, float]:
    """Evaluate at every step count in ``cfg_eval.num_steps`` (the reference evaluates k = 1, 2, 4, 8).

    ``cfg_eval`` holds ``num_steps`` (an int or a list), ``num_samples`` (best-of-N) and ``num_episodes``;
    metrics are named ``eval/M<m>/<metric>``, plus ``time/eval_s``. Used by the training loop and by
    :class:`~torchrl_sorl.algorithms.SORLEvaluationHook`.
    """
    start = time.perf_counter()
    metrics: dict[str, float] = {}
    for num_steps in _as_list(cfg_eval["num_steps"]):
        with acting_policy(loss, int(num_steps), int(cfg_eval["num_samples"])) as policy:
            result = evaluate_policy(policy, env, num_episodes=int(cfg_eval["num_episodes"]), seed=seed)
        metrics.update({f"eval/M{num_steps}/{k}": float(v) for k, v in result.items()})
    metrics["time/eval_s"] = time.perf_counter() - start
    return metrics


def _as_list(value: Any) -> list:
    return list(value) if isinstance(value, (list, tuple)) else [value]


def _save(path_dir: Path, step: int, loss: LossModule, updater: Any, cfg: Mapping, record: Mapping,
          keep_last: int) -> Path:
    path = save_checkpoint(
        checkpoint_path(path_dir, step),
        {
            "step": step,
            "loss": loss.state_dict(),
            "optimizers": updater.state_dict(),
            "rng": capture_rng_state(),
            "config": dict(cfg),
            **record,
        },
    )
    rotate_checkpoints(path_dir, keep_last)
    return path


def train(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """Train SORL offline on ``cfg.task``'s dataset, evaluate in its OGBench env, write the scaling report.

    ``cfg`` is the resolved Hydra config as plain containers (see ``conf/config.yaml``), validated in full
    before anything is loaded or generated; the run then owns ``cfg.output_dir`` (see ``docs/validation.md``).
    Returns a summary with the final evaluation, the last validation losses, the sweep rows and the output paths.
    """
    validate_train_config(cfg)
    out_dir = Path(cfg["output_dir"])
    with own_output_dir(out_dir, resume=bool(cfg["resume"]), overwrite=bool(cfg["overwrite"])) as ckpt_dir:
        return _train(cfg, out_dir, ckpt_dir)


def _train(cfg: Mapping[str, Any], out_dir: Path, ckpt_dir: Path) -> dict[str, Any]:
    seed = int(cfg["seed"])
    torch.manual_seed(seed)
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
    env = make_ogbench_env(cfg["task"]["name"], num_envs=int(cfg["eval"]["num_envs"]), seed=seed)
    check_dataset_matches_env(data, env, cfg["task"])
    if int(optim["batch_size"]) > len(buffer):
        log.warning("optim.batch_size=%d exceeds the dataset's %d transitions: batches repeat transitions",
                    int(optim["batch_size"]), len(buffer))
    obs_dim = env.observation_spec_unbatched["observation"].shape[-1]
    loss = build_method_loss(obs_dim, env.action_spec_unbatched, cfg["network"], cfg["loss"]).to(device)
    updater = build_updater(loss, optim, cfg["compile"])
    identity = run_identity(cfg, loss, fingerprint)
    start_step, resumes = resume_run(ckpt_dir, cfg, loss, updater, identity) if cfg["resume"] else (0, [])
    record = {**identity, "resumes": resumes}

    logger = _make_logger(cfg, out_dir)
    total = int(optim["gradient_steps"])
    log_every = int(cfg["logger"]["log_interval"])
    ckpt_every = int(cfg["checkpoint"]["interval"])
    eval_every = int(cfg["eval"]["interval"])
    keep_last = int(cfg["checkpoint"]["keep_last"])
    eval_metrics: dict[str, float] = {}
    val_metrics: dict[str, float] = {}
    progress = tqdm(range(start_step, total), initial=start_step, total=total, desc=method_name(cfg["loss"]).upper(),
                    disable=not cfg["logger"].get("progress", True))
    window_start, window_steps = time.perf_counter(), 0
    for step in progress:
        batch = buffer.sample().to(device)
        metrics = updater.step(batch)
        done = step + 1
        window_steps += 1
        check_finite({k: v for k, v in metrics.items() if k.endswith("loss") or "/loss_" in k}, step=done)
        if done % log_every == 0 or done == total:
            rate = window_steps / (time.perf_counter() - window_start)
            scalars = {k: float(v) for k, v in metrics.items()}
            scalars["time/updates_per_s"] = rate
            _log(logger, scalars, done)
            progress.set_postfix(critic=f"{scalars['critic/loss']:.3f}", ups=f"{rate:.1f}")
            window_start, window_steps = time.perf_counter(), 0
        if val_buffer is not None and done % val_every == 0:
            val_metrics = validation_losses(loss, val_buffer, seed=seed, step=done)
            _log(logger, val_metrics, done)
        if eval_every > 0 and done % eval_every == 0 and done != total:
            eval_metrics = evaluate_steps(loss, env, cfg["eval"], seed)
            _log(logger, eval_metrics, done)
            log.info("step %d: %s", done, eval_metrics)
        if ckpt_every > 0 and done % ckpt_every == 0:
            _save(ckpt_dir, done, loss, updater, cfg, record, keep_last)
    if start_step < total:
        _save(ckpt_dir, total, loss, updater, cfg, record, keep_last)
    summary: dict[str, Any] = {"step": total, "output_dir": str(out_dir)}
    if cfg["eval"]["final"]:
        eval_metrics = evaluate_steps(loss, env, cfg["eval"], seed)
        _log(logger, eval_metrics, total)
        log.info("final evaluation: %s", eval_metrics)
    summary["eval"] = eval_metrics
    summary["validation"] = val_metrics
    if cfg["eval"].get("video", False):
        summary["video"] = _video(loss, cfg, out_dir / "videos" / f"step_{total}.gif", seed)
    sweep = cfg["eval"]["sweep"]
    if sweep["enabled"]:
        summary["sweep"], summary["report"] = scaling_sweep(loss, env, sweep, seed, out_dir / "scaling", cfg)
    env.close()
    return summary


def _video(loss: LossModule, cfg: Mapping[str, Any], path: Path, seed: int) -> Path:
    """One evaluation episode of the configured policy as a GIF (needs ``MUJOCO_GL=egl`` without a display)."""
    render_env = make_ogbench_env(cfg["task"]["name"], render=True, seed=seed)
    num_steps = int(_as_list(cfg["eval"]["num_steps"])[-1])
    with acting_policy(loss, num_steps, int(cfg["eval"]["num_samples"])) as policy:
        written = record_video(policy, render_env, path, seed=seed, max_steps=int(cfg["eval"]["video_max_steps"]))
    render_env.close()
    return written


def scaling_sweep(loss: LossModule, env, sweep: Mapping[str, Any], seed: int, out_dir: Path,
                  cfg: Mapping[str, Any]) -> tuple[list[dict], dict[str, Path]]:
    """Steps x best-of-N sweep of the trained policy; CSV, markdown table and plots in ``out_dir``."""
    with policy_maker(loss) as make:
        rows = run_scaling_sweep(
            make, env,
            num_steps=[int(m) for m in sweep["num_steps"]], num_samples=[int(n) for n in sweep["num_samples"]],
            num_episodes=int(sweep["num_episodes"]), seed=seed, extra=sweep_extra(cfg["loss"]),
        )
    report = write_scaling_report(rows, out_dir, title=f"{method_name(cfg['loss']).upper()} on {cfg['task']['name']}")
    return rows, report

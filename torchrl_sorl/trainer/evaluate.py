"""Standalone evaluation of a saved SORL (or FQL) checkpoint of either entry script (``examples/sorl/evaluate.py``)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra.utils
from omegaconf import OmegaConf
from torchrl.envs import EnvBase
from torchrl.objectives.common import LossModule

from torchrl_sorl.checkpoint import (
    parameter_shapes,
    read_checkpoint,
    resolve_checkpoint,
    verify_checkpoint,
)
from torchrl_sorl.evaluation import make_ogbench_env
from torchrl_sorl.interrupts import interrupts_kept
from torchrl_sorl.trainer.config_schema import (
    ConfigError,
    one_step_problem,
    validate_evaluate_config,
)
from torchrl_sorl.trainer.loop import scaling_sweep
from torchrl_sorl.trainer.methods import build_method_loss, method_of

__all__ = ["evaluate_checkpoint"]


def _task(train_cfg: Mapping[str, Any]) -> str:
    """The task a checkpoint's config trained on: ``task.name`` (examples/sorl/train.py) or ``env.name``
    (examples/torchrl_native/train_sorl.py, TorchRL's config tree)."""
    if "trainer" in train_cfg:
        return str(OmegaConf.create(train_cfg).env.name)
    return train_cfg["task"]["name"]


def _rebuild_loss(train_cfg: Mapping[str, Any], env: EnvBase) -> LossModule:
    """The loss module (untrained) that the checkpoint's own config describes, sized by ``env``."""
    obs_dim = env.observation_spec_unbatched["observation"].shape[-1]
    if "trainer" not in train_cfg:
        return build_method_loss(obs_dim, env.action_spec_unbatched, train_cfg["network"], train_cfg["loss"])
    # imported here, not at the top: it fills TorchRL's ConfigStore groups (one is named "checkpoint"), which
    # examples/sorl/evaluate.py's own config must not see; it registers the ${ogbench_dim:...} resolver
    import torchrl_sorl.trainer.torchrl_configs  # noqa: F401, PLC0415

    loss = hydra.utils.instantiate(OmegaConf.create(train_cfg).loss)  # a partial (loss=sorl) or TorchRL's FQLLoss
    return loss if isinstance(loss, LossModule) else loss(obs_dim=obs_dim, action_dim=env.action_spec_unbatched.shape[-1])


def evaluate_checkpoint(cfg: Mapping[str, Any]) -> tuple[list[dict], dict[str, Path]]:
    """Rebuild the checkpoint's networks from its own config, load them, and run the scaling sweep.

    ``cfg`` is validated first (``conf/evaluate.yaml``'s keys, ranges and paths). ``cfg.checkpoint`` is a
    checkpoint or a run's checkpoint directory (its newest), of either entry script; it is read without pickle and
    checked against its digest, and refused if its parameter shapes do not match the networks its config describes.

    Examples:
        >>> # rows, report = evaluate_checkpoint({"checkpoint": "outputs/<task>/seed0/checkpoints", "seed": 0, ...})
    """
    validate_evaluate_config(cfg)
    path = resolve_checkpoint(cfg["checkpoint"])
    state = read_checkpoint(path, ["config", "loss_module"])
    task = _task(state["config"])
    env = make_ogbench_env(task, num_envs=int(cfg["num_envs"]), seed=int(cfg["seed"]))
    loss = _rebuild_loss(state["config"], env)
    if method_of(loss) == "fql":
        problem = one_step_problem("sweep.num_steps", cfg["sweep"]["num_steps"])
        if problem:
            raise ConfigError(f"invalid evaluation config (1 problem(s)):\n  {problem} (the checkpoint is FQL's)")
    verify_checkpoint({"parameter_shapes": parameter_shapes({"loss": state["loss_module"]})},
                      {"parameter_shapes": parameter_shapes({"loss": loss})}, source=path)
    loss.load_state_dict(state["loss_module"])
    loss.to(cfg["device"])
    with interrupts_kept():
        rows, report = scaling_sweep(loss, env, cfg["sweep"], int(cfg["seed"]), Path(cfg["output_dir"]), task)
    env.close()
    return rows, report

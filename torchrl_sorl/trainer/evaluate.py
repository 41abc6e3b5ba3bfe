"""Standalone evaluation of a saved SORL (or FQL) checkpoint (``examples/sorl/evaluate.py``)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchrl_sorl.checkpoint import load_checkpoint, parameter_shapes, verify_checkpoint
from torchrl_sorl.evaluation import make_ogbench_env
from torchrl_sorl.interrupts import interrupts_kept
from torchrl_sorl.trainer.config_schema import (
    ConfigError,
    one_step_problem,
    validate_evaluate_config,
)
from torchrl_sorl.trainer.loop import scaling_sweep
from torchrl_sorl.trainer.methods import build_method_loss, method_name

__all__ = ["evaluate_checkpoint"]


def evaluate_checkpoint(cfg: Mapping[str, Any]) -> tuple[list[dict], dict[str, Path]]:
    """Rebuild the checkpoint's networks from its own config, load them, and run the scaling sweep.

    ``cfg`` is validated first (``conf/evaluate.yaml``'s keys, ranges and paths). The checkpoint is loaded safely (weights only) and refused if its parameter shapes do not match the
    networks its config describes.

    Examples:
        >>> # rows, report = evaluate_checkpoint({"checkpoint": "step_0000020000.pt", "seed": 0, ...})
    """
    validate_evaluate_config(cfg)
    path = Path(cfg["checkpoint"])
    state = load_checkpoint(path)
    train_cfg = state["config"]
    if method_name(train_cfg["loss"]) == "fql":
        problem = one_step_problem("sweep.num_steps", cfg["sweep"]["num_steps"])
        if problem:
            raise ConfigError(f"invalid evaluation config (1 problem(s)):\n  {problem} (the checkpoint is FQL's)")
    env = make_ogbench_env(train_cfg["task"]["name"], num_envs=int(cfg["num_envs"]), seed=int(cfg["seed"]))
    obs_dim = env.observation_spec_unbatched["observation"].shape[-1]
    loss = build_method_loss(obs_dim, env.action_spec_unbatched, train_cfg["network"], train_cfg["loss"])
    verify_checkpoint(state, {"parameter_shapes": parameter_shapes({"loss": loss})}, source=path)
    loss.load_state_dict(state["loss"])
    loss.to(cfg["device"])
    with interrupts_kept():
        rows, report = scaling_sweep(loss, env, cfg["sweep"], int(cfg["seed"]), Path(cfg["output_dir"]), train_cfg)
    env.close()
    return rows, report

"""A checkpoint's policy at a fixed (M, N) as one deployable file (``examples/sorl/export.py``).

The loss is rebuilt from the checkpoint's own config and loaded as :func:`~torchrl_sorl.trainer.evaluate.
evaluate_checkpoint` loads it; the policy is the acting policy of :func:`torchrl_sorl.acting.acting_policy` at
(M, N); :func:`torchrl_sorl.export.export_policy` writes it with the task, the checkpoint and its digest in the
file's metadata.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchrl.checkpoint import Checkpoint

from torchrl_sorl.acting import policy_maker
from torchrl_sorl.checkpoint import DIGEST_KEY, read_checkpoint, resolve_checkpoint
from torchrl_sorl.envs import make_ogbench_env
from torchrl_sorl.export import export_policy
from torchrl_sorl.methods import method_of
from torchrl_sorl.trainer.config_schema import ConfigError, validate_export_config
from torchrl_sorl.trainer.evaluate import load_trained_loss, rebuild_loss, task_of

__all__ = ["export_checkpoint"]


def export_checkpoint(cfg: Mapping[str, Any]) -> tuple[Path, dict[str, Any]]:
    """Export ``cfg.checkpoint``'s policy at ``cfg.num_steps`` M and best-of-``cfg.num_samples`` to ``cfg.output``.

    ``cfg`` is validated first (``conf/export.yaml``); the checkpoint is read and checked as for evaluation.
    FQL checkpoints are refused: export covers SORL's shortcut policies (FQL's one-step policy has no plain-tensor
    form here). Returns the written path and the artifact's metadata.

    Examples:
        >>> # path, meta = export_checkpoint({"checkpoint": "outputs/<task>/seed0/checkpoints", "num_steps": 8,
        >>> #                                 "num_samples": 1, "format": "pt2", "output": "policy.pt2", ...})
    """
    validate_export_config(cfg)
    path = resolve_checkpoint(cfg["checkpoint"])
    state = read_checkpoint(path, ["config", "loss_module"])
    task = task_of(state["config"])
    env = make_ogbench_env(task)
    try:
        method = method_of(rebuild_loss(state["config"], env))
        if not method.exportable:
            raise ConfigError(f"invalid export config (1 problem(s)):\n  checkpoint={cfg['checkpoint']!r}: an "
                              f"{method.name.upper()} checkpoint; export covers SORL's shortcut-model policies only")
        loss = load_trained_loss(path, state, env).cpu()
    finally:
        env.close()
    num_steps, num_samples = int(cfg["num_steps"]), int(cfg["num_samples"])
    source = {"task": task, "method": method.name, "checkpoint": str(path),
              "checkpoint_digest": Checkpoint.manifest(path).get("metadata", {}).get(DIGEST_KEY),
              "loss_settings": method.settings(loss)}
    with policy_maker(loss, cfg.get("verifier", "argmax")) as make:
        policy = make(num_steps, num_samples)
        metadata = export_policy(policy, cfg["output"], num_steps=num_steps, num_samples=num_samples,
                                 format=cfg["format"], noise_input=bool(cfg["noise_input"]), threads=cfg["threads"],
                                 source=source)
    return Path(cfg["output"]), metadata

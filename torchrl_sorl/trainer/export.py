"""A checkpoint's policy at a fixed (M, N) as one deployable file (``examples/sorl/export.py``).

The loss is rebuilt from the checkpoint's own config and loaded as :func:`~torchrl_sorl.trainer.evaluate.
evaluate_checkpoint` loads it; the policy is the acting policy of :func:`torchrl_sorl.acting.acting_policy` at
(M, N); :func:`torchrl_sorl.export.export_policy` writes it with the task, the checkpoint and its digest in the
file's metadata.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchrl.checkpoint import Checkpoint

from torchrl_sorl.acting import policy_maker
from torchrl_sorl.checkpoint import DIGEST_KEY, read_checkpoint, resolve_checkpoint
from torchrl_sorl.export import export_policy
from torchrl_sorl.methods import method_of
from torchrl_sorl.modules.verifier import DEFAULT_VERIFIER
from torchrl_sorl.scaling import CALL_LATENCY_KEY, Cell, choose_cell, read_scaling_rows
from torchrl_sorl.trainer.builders import make_task_env
from torchrl_sorl.trainer.config_schema import ConfigError, validate_export_config
from torchrl_sorl.trainer.evaluate import load_trained_loss, rebuild_loss, task_of

__all__ = ["budget_cell", "export_checkpoint"]

_log = logging.getLogger(__name__)


def budget_cell(cfg: Mapping[str, Any]) -> Cell:
    """The fixed (M, N) cell of ``cfg.report`` (a scaling CSV) with the highest success whose ``cfg.budget_latency``
    fits ``cfg.budget_ms`` (:func:`~torchrl_sorl.scaling.choose_cell`; adaptive rules are left out: a file is fixed
    at one M); an impossible budget or a report without the column is a :class:`ConfigError`."""
    try:
        cell = choose_cell(read_scaling_rows(Path(cfg["report"]).expanduser()), float(cfg["budget_ms"]),
                           latency_key=cfg.get("budget_latency", CALL_LATENCY_KEY), fixed_only=True)
    except (KeyError, ValueError) as error:
        message = error.args[0] if isinstance(error, KeyError) else str(error)
        raise ConfigError(f"invalid export config (1 problem(s)):\n  budget_ms={cfg['budget_ms']!r}, "
                          f"report={cfg['report']!r}: {message}") from None
    _log.info("budget %g ms: M=%s, N=%d, success %.3g at %.4g ms", cfg["budget_ms"],
              cell.num_steps, cell.num_samples, cell.success_rate, cell.latency_ms)
    return cell


def _check_report_settings(report: str, settings: Mapping[str, Any]) -> None:
    """Refuse a report whose rows record another task or other loss settings (``max_k_backprop``, ...) than the
    checkpoint's, or (best-of-N) another ranking rule than the export's ``verifier``: its latencies and successes
    were measured on another policy. (Rows name no checkpoint: another seed's report of the same task passes.)"""
    rows = read_scaling_rows(Path(report).expanduser())
    other = {key: sorted({row[key] for row in rows if key in row and row[key] != value}, key=str)
             for key, value in settings.items()}
    other = {key: values for key, values in other.items() if values}
    if other:
        found = ", ".join(f"{key}={values} (the exported policy's: {settings[key]!r})" for key, values in other.items())
        raise ConfigError(f"invalid export config (1 problem(s)):\n  report={report!r}: its rows record {found}; "
                          "allowed: a report of this checkpoint")


def export_checkpoint(cfg: Mapping[str, Any]) -> tuple[Path, dict[str, Any]]:
    """Export ``cfg.checkpoint``'s policy at ``cfg.num_steps`` M and best-of-``cfg.num_samples`` to ``cfg.output``,
    or, with ``cfg.budget_ms`` and ``cfg.report``, at the report's best cell within the budget (:func:`budget_cell`,
    recorded in the metadata as ``chosen_cell``).

    ``cfg`` is validated first (``conf/export.yaml``); the checkpoint is read and checked as for evaluation.
    FQL checkpoints are refused: export covers SORL's shortcut policies (FQL's one-step policy has no plain-tensor
    form here). Returns the written path and the artifact's metadata.

    Examples:
        >>> # path, meta = export_checkpoint({"checkpoint": "outputs/<task>/seed0/checkpoints", "num_steps": 8,
        >>> #                                 "num_samples": 1, "format": "pt2", "output": "policy.pt2", ...})
    """
    validate_export_config(cfg)
    cell = None if cfg.get("budget_ms") is None else budget_cell(cfg)
    path = resolve_checkpoint(cfg["checkpoint"])
    state = read_checkpoint(path, ["config", "loss_module"])
    task = task_of(state["config"])
    env = make_task_env(task)
    try:
        method = method_of(rebuild_loss(state["config"], env))
        if not method.exportable:
            raise ConfigError(f"invalid export config (1 problem(s)):\n  checkpoint={cfg['checkpoint']!r}: an "
                              f"{method.name.upper()} checkpoint; export covers SORL's shortcut-model policies only")
        loss = load_trained_loss(path, state, env).cpu()
    finally:
        env.close()
    source = {"task": task["name"], "task_source": task["source"], **({"task_env": task["env"]} if task.get("env") else {}),
              "method": method.name, "checkpoint": str(path),
              "checkpoint_digest": Checkpoint.manifest(path).get("metadata", {}).get(DIGEST_KEY),
              "loss_settings": method.settings(loss)}
    verifier = cfg.get("verifier", DEFAULT_VERIFIER)
    if cell is None:
        num_steps, num_samples = int(cfg["num_steps"]), int(cfg["num_samples"])
    else:
        num_steps, num_samples = cell.num_steps, cell.num_samples
        ranked = {"verifier": verifier} if num_samples > 1 else {}  # who picked the candidate
        _check_report_settings(cfg["report"], {"task": task["name"], **source["loss_settings"], **ranked})
        source["chosen_cell"] = {"budget_ms": cfg["budget_ms"], "report": str(cfg["report"]),
                                 "latency_key": cfg.get("budget_latency", CALL_LATENCY_KEY), **dataclasses.asdict(cell)}
    with policy_maker(loss, verifier) as make:
        policy = make(num_steps, num_samples)
        metadata = export_policy(policy, cfg["output"], num_steps=num_steps, num_samples=num_samples,
                                 format=cfg["format"], noise_input=bool(cfg["noise_input"]), threads=cfg["threads"],
                                 source=source)
    return Path(cfg["output"]), metadata

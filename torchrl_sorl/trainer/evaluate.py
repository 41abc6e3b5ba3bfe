"""Standalone evaluation of a saved SORL (or FQL) checkpoint of either entry script, or of a policy exported from
one (``examples/sorl/evaluate.py``)."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra.utils
from omegaconf import OmegaConf
from torchrl.envs import EnvBase
from torchrl.objectives.common import LossModule

from torchrl_sorl.checkpoint import (
    CheckpointMismatchError,
    read_checkpoint,
    resolve_checkpoint,
    verify_network_shapes,
)
from torchrl_sorl.export import load_exported
from torchrl_sorl.interrupts import interrupts_kept
from torchrl_sorl.methods import method_name, method_named, method_of
from torchrl_sorl.scaling import run_scaling_sweep, write_scaling_report
from torchrl_sorl.trainer.builders import make_task_env, task_source
from torchrl_sorl.trainer.config_schema import ConfigError, SweepSettings, validate_evaluate_config
from torchrl_sorl.trainer.loop import scaling_sweep
from torchrl_sorl.trainer.native_config import MOUNTS, main_view

__all__ = ["evaluate_checkpoint", "load_trained_loss", "rebuild_loss", "task_of"]

log = logging.getLogger(__name__)


def _native(train_cfg: Mapping[str, Any]) -> bool:
    """A checkpoint of ``examples/torchrl_native/train_sorl.py`` (TorchRL's config tree), not of ``conf/``'s."""
    return "trainer" in train_cfg


def task_of(train_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The task a checkpoint's config trained on (``name`` and ``source``, and a transition-arrays file's gymnasium
    ``env``): ``task`` (examples/sorl/train.py) or ``env.name`` (examples/torchrl_native/train_sorl.py, TorchRL's
    config tree: OGBench)."""
    if _native(train_cfg):
        return {"name": str(OmegaConf.create(train_cfg).env.name), "source": "ogbench"}
    task = train_cfg["task"]
    return {"name": task["name"], "source": task_source(task), "download": task.get("download", False),
            **({"env": task["env"]} if task.get("env") else {})}


def rebuild_loss(train_cfg: Mapping[str, Any], env: EnvBase) -> LossModule:
    """The loss module (untrained) that the checkpoint's own config describes, sized by ``env``: its method's
    ``build_loss`` over ``conf/``'s settings, a native SORL checkpoint's read in ``conf/``'s names
    (:func:`~torchrl_sorl.trainer.native_config.main_view`). A native checkpoint of TorchRL's own ``loss=fql`` is
    rebuilt by TorchRL's config (its networks' ``model=fql_*`` groups)."""
    obs_dim = env.observation_spec_unbatched["observation"].shape[-1]
    native_sorl = _native(train_cfg) and train_cfg["loss"].get("_target_") in MOUNTS["loss"]
    if not _native(train_cfg) or native_sorl:
        main = main_view(train_cfg) if native_sorl else train_cfg
        method = method_named(method_name(main["loss"]))
        return method.build_loss(obs_dim, env.action_spec_unbatched, main["network"], main["loss"])
    # imported here, not at the top: it fills TorchRL's ConfigStore groups (one is named "checkpoint"), which
    # examples/sorl/evaluate.py's own config must not see; it registers the ${ogbench_dim:...} resolver
    import torchrl_sorl.trainer.torchrl_configs  # noqa: F401, PLC0415

    loss = hydra.utils.instantiate(OmegaConf.create(train_cfg).loss)  # TorchRL's FQLLoss
    return loss if isinstance(loss, LossModule) else loss(obs_dim=obs_dim, action_dim=env.action_spec_unbatched.shape[-1])


def load_trained_loss(path: Path, state: Mapping[str, Any], env: EnvBase) -> LossModule:
    """The loss that checkpoint ``path``'s config describes (``state``: its ``config`` and ``loss_module``, as
    :func:`~torchrl_sorl.checkpoint.read_checkpoint` returns them), refused unless its parameter shapes match, with
    the checkpoint's weights loaded."""
    loss = rebuild_loss(state["config"], env)
    verify_network_shapes(state["loss_module"], loss, source=path)
    loss.load_state_dict(state["loss_module"])
    return loss


def evaluate_checkpoint(cfg: Mapping[str, Any]) -> tuple[list[dict], dict[str, Path]]:
    """Rebuild the checkpoint's networks from its own config, load them, and run the scaling sweep.

    ``cfg`` is validated first (``conf/evaluate.yaml``'s keys, ranges and paths). ``cfg.checkpoint`` is a
    checkpoint or a run's checkpoint directory (its newest), of either entry script; it is read without pickle and
    checked against its digest, and refused if its parameter shapes do not match the networks its config describes.
    ``cfg.checkpoint`` may also be a policy file of ``examples/sorl/export.py``: its own (M, N) cell is evaluated
    (:func:`evaluate_exported`).

    Examples:
        >>> # rows, report = evaluate_checkpoint({"checkpoint": "outputs/<task>/seed0/checkpoints", "seed": 0, ...})
    """
    validate_evaluate_config(cfg)
    if Path(cfg["checkpoint"]).expanduser().is_file():
        return evaluate_exported(cfg)
    path = resolve_checkpoint(cfg["checkpoint"])
    state = read_checkpoint(path, ["config", "loss_module"])
    task = task_of(state["config"])
    env = make_task_env(task, num_envs=int(cfg["num_envs"]), seed=int(cfg["seed"]))
    loss = rebuild_loss(state["config"], env)
    method = method_of(loss)
    problems = method.sweep_problems(cfg["sweep"], "sweep.")
    if problems:
        raise ConfigError(f"invalid evaluation config ({len(problems)} problem(s)):\n  "
                          + "\n  ".join(f"{p} (the checkpoint is {method.name.upper()}'s)" for p in problems))
    loss = load_trained_loss(path, state, env)
    loss.to(cfg["device"])
    with interrupts_kept():
        rows, report = scaling_sweep(loss, env, cfg["sweep"], int(cfg["seed"]), Path(cfg["output_dir"]), task["name"])
    env.close()
    return rows, report


def exported_sweep_problems(sweep: Mapping[str, Any], meta: Mapping[str, Any], name: str) -> list[str]:
    """What a sweep config asks of an exported file that it cannot give: the file is fixed at one (M, N) and, for
    N > 1, one ranking rule. A grid or verifier left at its default is the file's; one set to anything else than the
    file's own is refused (it would be dropped), naming the file's.

    >>> exported_sweep_problems({"num_steps": [1, 2, 4, 8, 16], "num_samples": [1, 4, 16, 32], "verifier": "lcb:1"},
    ...                         {"num_steps": 8, "num_samples": 8, "verifier": "argmax"}, "policy.onnx")
    ["sweep.verifier='lcb:1': policy.onnx ranks its best-of-8 by 'argmax', fixed at export (export.py verifier=lcb:1 writes one that ranks by it)"]
    """
    defaults = SweepSettings()
    cell = {"num_steps": int(meta["num_steps"]), "num_samples": int(meta["num_samples"])}
    problems = [f"sweep.{key}={sweep[key]!r}: {name} is fixed at {key}={value}; omit it or give [{value}]"
                for key, value in cell.items() if sweep[key] not in (getattr(defaults, key), [value])]
    verifier, own = sweep["verifier"], meta.get("verifier")
    if verifier != defaults.verifier and verifier != own:
        problems.append(f"sweep.verifier={verifier!r}: {name} samples one action (N = 1), no rule ranks it" if own is None
                        else f"sweep.verifier={verifier!r}: {name} ranks its best-of-{cell['num_samples']} by {own!r}, "
                             f"fixed at export (export.py verifier={verifier} writes one that ranks by it)")
    return problems


def evaluate_exported(cfg: Mapping[str, Any]) -> tuple[list[dict], dict[str, Path]]:
    """An exported policy (``cfg.checkpoint`` a file of ``examples/sorl/export.py``) on the task it records: the one
    (M, N) cell it was exported at, with ``sweep.num_episodes`` episodes and the same seeds as a checkpoint's sweep
    (so the row is that checkpoint's row for the same cell); a grid or verifier that is not the file's is refused
    (:func:`exported_sweep_problems`), and the report's rows name the file's verifier.
    Refused when its observation width or action bounds are not the task environment's."""
    path = Path(cfg["checkpoint"]).expanduser()
    policy = load_exported(path)
    meta = policy.metadata
    task = meta.get("task")
    if not task:
        raise CheckpointMismatchError(f"refusing {path}: it records no task (exported without a checkpoint), so "
                                      "the environment to evaluate it in is unknown.")
    source = meta.get("task_source", "ogbench")
    if source == "arrays" and not meta.get("task_env"):
        raise CheckpointMismatchError(f"refusing {path}: exported from a transition-arrays run without its gymnasium "
                                      "env recorded (task_env), so the environment to evaluate it in is unknown; "
                                      "export it again from its checkpoint.")
    env = make_task_env({"name": task, "source": source, "env": meta.get("task_env")}, num_envs=int(cfg["num_envs"]),
                        seed=int(cfg["seed"]))
    spec = env.action_spec_unbatched
    found = {"observation_dim": env.observation_spec_unbatched[meta["observation_key"]].shape[-1],
             "action_low": spec.space.low.tolist(), "action_high": spec.space.high.tolist()}
    problems = [f"{key} {meta[key]} (the environment's: {value})" for key, value in found.items() if meta[key] != value]
    if problems:
        env.close()
        raise CheckpointMismatchError(f"refusing {path}: exported with " + ", ".join(problems) + f" for {task}.")
    cell = (policy.num_steps, policy.num_samples)
    problems = exported_sweep_problems(cfg["sweep"], meta, path.name)
    if problems:
        env.close()
        raise ConfigError(f"invalid evaluation config ({len(problems)} problem(s)):\n  " + "\n  ".join(problems))
    log.info("%s is fixed at M=%d, N=%d: evaluating that cell", path, *cell)
    actor = policy.as_actor()
    with interrupts_kept():
        rows = run_scaling_sweep(lambda m, n: actor, env, num_steps=[cell[0]], num_samples=[cell[1]],
                                 num_episodes=int(cfg["sweep"]["num_episodes"]), seed=int(cfg["seed"]),
                                 extra={"task": task, **(meta.get("loss_settings") or {}),
                                        "verifier": meta.get("verifier") or "none"})
        title = f"{meta.get('method', 'sorl').upper()} on {task} (exported policy {path.name}, {meta['format']})"
        report = write_scaling_report(rows, Path(cfg["output_dir"]), title=title)
    env.close()
    return rows, report

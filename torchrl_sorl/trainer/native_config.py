"""The TorchRL-native door (``loss=sorl trainer=sorl ...`` in TorchRL's config groups) as names of the one config tree.

``conf/`` (package data, ``CONF_DIR``) declares every setting, default and
per-environment value once. The native door's SORL keys are other names for the same settings: ``NATIVE_KEYS``
maps each (by its place in ``examples/torchrl_native/config/config.yaml``) to its key in ``conf/``. That one map
gives everything the native door needs:

- :func:`native_task_overrides`: ``task=<OGBench task>`` on the native door, that task's settings composed from
  ``conf/`` (its environment's network, loss coefficients, discount, lr, budget, ...) as native overrides;
- :func:`validate_native_config`: the native config checked with the rules of ``conf/``'s keys;
- ``NATIVE_FIXED``: the settings a resume may not change;
- :func:`main_view`: a native checkpoint's config in ``conf/``'s names, which the evaluator rebuilds the loss from.

Espinosa-Dice et al., arXiv 2505.22866.

Examples:
    >>> NATIVE_KEYS["loss.actor_network.hidden_sizes"], NATIVE_KEYS["trainer.tau"]
    ('network.actor_hidden', 'optim.tau')
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from torchrl_sorl.trainer.config_schema import (
    BOOLEAN,
    LOSSES,
    POSITIVE,
    STEP_COUNT_OR_COUNTS,
    STRING,
    TRAIN,
    GenerateSettings,
    Rule,
    SORLLossSettings,
    UpdateSettings,
    _device_problem,
    _raise,
    _schema_problems,
    _task_problems,
    choice,
    compose_train_config,
    flatten,
    integer,
    nullable,
    number,
)

__all__ = ["MOUNTS", "NATIVE_KEYS", "NATIVE_RULES", "main_view", "native_command_line", "native_command_parts", "native_task_overrides",
           "task_config", "validate_native_config"]

_TARGETS = "torchrl_sorl.trainer.torchrl_configs."
#: Where the native config mounts each of this project's groups, and the ``_target_`` of each.
MOUNTS = {"loss": (_TARGETS + "make_sorl_loss",), "trainer": (_TARGETS + "make_sorl_trainer",),
          "dataset": (_TARGETS + "make_ogbench_dataset",), "env": (_TARGETS + "make_ogbench_training_env",),
          "optimizer": ("torch.optim.Adam", "torch.optim.AdamW")}

#: The native door's key -> ``conf/``'s key for the same setting (the one map between the two doors).
NATIVE_KEYS: dict[str, str] = {
    "task_name": "task.name",
    "trainer.seed": "seed",
    "dataset.dataset_dir": "task.dataset_dir",
    "dataset.download": "task.download",
    **{f"dataset.generate.{f.name}": f"task.generate.{f.name}" for f in fields(GenerateSettings)},
    "dataset.batch_size": "optim.batch_size",
    "dataset.storage": "replay_buffer.storage",
    "loss.actor_network.hidden_sizes": "network.actor_hidden",
    "loss.actor_network.layer_norm": "network.actor_layer_norm",
    "loss.qvalue_network.hidden_sizes": "network.critic_hidden",
    "loss.qvalue_network.layer_norm": "network.critic_layer_norm",
    **{f"loss.{f.name}": f"loss.{f.name}" for f in fields(SORLLossSettings)},
    "optimizer.lr": "optim.lr",
    **{f"trainer.{f.name}": f"optim.{f.name}" for f in fields(UpdateSettings) if f.name != "lr"},  # trainer.lr:
    # ${optimizer.lr} in the native config (used only with optimizer=null)
    "trainer.compile": "compile.enabled",
    "trainer.fused": "compile.fused",
    "trainer.precision": "compile.precision",
    "trainer.eval_interval": "eval.interval",
    "trainer.eval_num_episodes": "eval.num_episodes",
    "trainer.eval_num_steps": "eval.num_steps",
    "trainer.eval_num_samples": "eval.num_samples",
    "trainer.eval_final": "eval.final",
    "trainer.log_interval": "logger.log_interval",
    "trainer.validation_interval": "logger.validation_interval",
    "trainer.save_trainer_interval": "checkpoint.interval",
    "checkpoint_rotation.keep_last": "checkpoint.keep_last",
}
#: The native keys whose rule is not their ``conf/`` key's: a native-only setting, or a narrower / nullable one.
_NATIVE_RULES: dict[str, dict[str, Rule]] = {
    "trainer": {
        "seed": nullable(TRAIN["seed"]), "batch_size": nullable(TRAIN["optim.batch_size"]), "lr": TRAIN["optim.lr"],
        "compile_cache_dir": TRAIN["compile.cache_dir"],
        "eval_num_steps": STEP_COUNT_OR_COUNTS,  # M's only: the native evaluation hook takes no adaptive entry
        "total_frames": integer(0), "offline_fraction": nullable(number(0, 1)), "optim_steps_per_batch": POSITIVE,
        "max_norm_growth": nullable(number(1, low_open=True)), "stop_on_nonfinite": BOOLEAN,
        "progress_bar": BOOLEAN, "save_trainer_interval": POSITIVE,
    },
    "dataset": {"name": STRING, "split": choice("train", "val")},  # the task's name: ${task_name}
    "env": {"num_envs": POSITIVE},  # one env for evaluation and online collection alike (not eval.num_envs)
}


def _rules_by_target() -> dict[str, dict[str, Rule]]:
    """Each native group's keys (relative to its mount) and their rules: ``conf/``'s rule for the mapped key."""
    known = {**TRAIN, **LOSSES["sorl"]}
    out: dict[str, dict[str, Rule]] = {}
    for native, key in NATIVE_KEYS.items():
        mount, _, sub = native.partition(".")
        for target in MOUNTS.get(mount, ()) if sub else ():
            out.setdefault(target, {})[sub] = known[key]
    for mount, extra in _NATIVE_RULES.items():
        for target in MOUNTS[mount]:
            out.setdefault(target, {}).update(extra)
    return out


NATIVE_RULES = _rules_by_target()
_ANY = Rule("anything", lambda v: True, optional=True)


def _hydra_value(value: Any) -> str:
    """``value`` as a Hydra command-line override value."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_hydra_value(v) for v in value) + "]"
    if isinstance(value, str):
        return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
    return repr(value)


@functools.cache
def _task_config(task: str, overrides: tuple[str, ...]) -> dict[str, Any]:
    return compose_train_config([f"task={task}", "output_dir=.", *overrides])  # (output_dir: not a setting here)


def task_config(task: str, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """``conf/`` composed for ``task`` (``output_dir=.``), as :func:`native_task_overrides` reads it: composed once
    per process and task, a fresh copy each call.

    >>> task_config("scene-play-singletask-task1")["loss"]["discount"]
    0.99
    """
    return copy.deepcopy(_task_config(task, tuple(overrides)))


@functools.cache
def _task_overrides(task: str, overrides: tuple[str, ...]) -> tuple[str, ...]:
    cfg = flatten(_task_config(task, overrides))
    return tuple(f"{native}={_hydra_value(cfg[key])}" for native, key in NATIVE_KEYS.items() if key in cfg)


def native_task_overrides(task: str = "default", overrides: Sequence[str] = ()) -> list[str]:
    """The overrides that give the native config (``examples/torchrl_native/config/config.yaml``) a task's settings:
    ``conf/`` composed with ``task=<task>`` (and ``overrides`` in ``conf/``'s names), every mapped setting as a
    native override. ``examples/torchrl_native/train_sorl.py`` puts them before the command line's own.

    >>> overrides = native_task_overrides("antmaze-large-navigate-singletask-task2")
    >>> [o for o in overrides if o.startswith(("task_name=", "loss.q_loss_coef=", "loss.actor_network.hidden_sizes="))]
    ["task_name='antmaze-large-navigate-singletask-task2-v0'", 'loss.actor_network.hidden_sizes=[512,512,512,512]', 'loss.q_loss_coef=500.0']
    """
    return list(_task_overrides(task, tuple(overrides)))


#: Hydra's command-line flags that take a value (the rest of ``-x`` / ``--x`` tokens take none), and ``--info``'s
#: optional one.
_VALUE_FLAGS = ("--config-name", "-cn", "--config-path", "-cp", "--config-dir", "-cd", "--cfg", "-c", "--package",
                "-p", "--experimental-rerun")
_INFO = ("--info", "-i"), ("all", "config", "defaults", "defaults-tree", "plugins", "searchpath")


def native_command_line(argv: Sequence[str]) -> list[str]:
    """:func:`native_command_parts` joined: the line the native script hands Hydra.

    >>> line = native_command_line(["-m", "task=cube-single-play-singletask-task2", "trainer.seed=1,2"])
    >>> line[0], line[1], line[-1]
    ('-m', "task_name='cube-single-play-singletask-task2-v0'", 'trainer.seed=1,2')
    """
    flags, injected, own = native_command_parts(argv)
    return [*flags, *injected, *own]


def native_command_parts(argv: Sequence[str]) -> tuple[list[str], list[str], list[str]]:
    """A native script's command line in three parts, joined in this order so that the command line still wins:
    Hydra's flags, its task's settings (:func:`native_task_overrides`; ``task=<OGBench task>``, default
    ``conf/``'s embedded default, picks them; none for ``--config-name fql``, TorchRL's ``loss=fql`` in its own
    names) and the command line's own overrides. On a resume
    (``resume=<run_dir>/checkpoints``) the own overrides gain the resumed run's ``run_dir`` unless they name one,
    so that the lock, the log and ``.hydra`` go where the checkpoints do; the script hands TorchRL's resume only
    the own overrides, so the task's injected settings do not override the checkpoint's saved ones.

    >>> native_command_parts(["resume=/r/checkpoints", "trainer.gradient_steps=8"])[2]
    ['resume=/r/checkpoints', 'trainer.gradient_steps=8', "run_dir='/r'"]
    """
    flags, overrides, i = [], [], 0
    while i < len(argv):
        token = argv[i]
        if token.startswith("-"):
            takes = token in _VALUE_FLAGS or (token in _INFO[0] and i + 1 < len(argv) and argv[i + 1] in _INFO[1])
            flags += argv[i:i + 1 + takes]
            i += 1 + takes
        else:
            overrides.append(token)
            i += 1
    resumed = [Path(v) for k, _, v in (o.partition("=") for o in overrides) if k == "resume" and v not in ("", "null")]
    if resumed:
        rotation = resumed[-1].parent if resumed[-1].name.startswith("checkpoint-") else resumed[-1]
        if rotation.name == "checkpoints" and not any(o.startswith("run_dir=") for o in overrides):
            overrides.append(f"run_dir={_hydra_value(str(rotation.parent))}")
    names = [flags[i + 1] for i, flag in enumerate(flags[:-1]) if flag in ("--config-name", "-cn")]
    if "fql" in names or any(flag.endswith("=fql") for flag in flags):
        return flags, [], overrides
    tasks = [o.partition("=")[2] for o in overrides if o.startswith("task=")]
    if len(tasks) > 1 or any("," in t for t in tasks):
        raise ValueError(f"task={tasks}: one task per run on the TorchRL-native door (launch one run per task)")
    rest = [o for o in overrides if not o.startswith("task=")]
    return flags, native_task_overrides(tasks[0] if tasks else "default"), rest


def main_view(native_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """A native config (resolved, or interpolations it can resolve itself) in ``conf/``'s names: the settings
    ``NATIVE_KEYS`` maps, nested (``{"network": {...}, "loss": {"name": "sorl", ...}, ...}``).

    >>> main_view({"task_name": "t", "trainer": {"tau": 0.02}, "loss": {"_target_": MOUNTS["loss"][0]}})
    {'task': {'name': 't'}, 'optim': {'tau': 0.02}, 'loss': {'name': 'sorl'}}
    """
    flat = flatten(OmegaConf.to_container(OmegaConf.create(dict(native_cfg)), resolve=True))
    view: dict[str, Any] = {}
    for native, key in NATIVE_KEYS.items():
        if native in flat:
            *parents, last = key.split(".")
            node = view
            for part in parents:
                node = node.setdefault(part, {})
            node[last] = flat[native]
    if flat.get("loss._target_") in MOUNTS["loss"]:
        view.setdefault("loss", {})["name"] = "sorl"
    return view


def _declared_keys(node: Any) -> set[str] | None:
    """The fields of a structured config node's dataclass (``None`` for a plain mapping: any key)."""
    kind = OmegaConf.get_type(node) if OmegaConf.is_dict(node) else None
    return {f.name for f in fields(kind)} if kind is not None and hasattr(kind, "__dataclass_fields__") else None


def _group_problems(prefix: str, node: DictConfig, values: Mapping[str, Any], schema: Mapping[str, Rule]) -> list[str]:
    """One native group's keys (and those of the sub-groups ``schema`` reaches into) against ``schema``; a key
    its config dataclass does not declare is unknown. Hydra's ``_target_``, ``_partial_``, ... are not settings."""
    flat: dict[str, Any] = {}
    declared = _declared_keys(node)
    allowed = set(values if declared is None else declared)
    for key, value in values.items():
        if isinstance(value, Mapping) and any(k.startswith(f"{key}.") for k in schema):
            inner = _declared_keys(node[key])
            flat.update({f"{key}.{k}": v for k, v in value.items()})
            allowed |= {f"{key}.{k}" for k in (value if inner is None else inner)}
        else:
            flat[key] = value
    checked = {**{prefix + k: _ANY for k in allowed if not k.rpartition(".")[2].startswith("_")},
               **{prefix + k: rule for k, rule in schema.items() if k in flat}}
    settings = {prefix + k: v for k, v in flat.items() if not k.rpartition(".")[2].startswith("_")}
    return _schema_problems(settings, checked)


def validate_native_config(cfg: DictConfig) -> None:
    """Raise :class:`~torchrl_sorl.trainer.config_schema.ConfigError` listing every problem of a composed
    TorchRL-native config (``examples/torchrl_native/train_sorl.py``), before anything is instantiated or data read.

    Each group whose ``_target_`` is one of this project's (``MOUNTS``: ``loss=sorl``, ``trainer=sorl``,
    ``replay_buffer=ogbench``, ``env=ogbench``, and TorchRL's Adam) has its keys checked with the rules of the
    ``conf/`` keys ``NATIVE_KEYS`` maps them to; a key that the group's config dataclass does not declare
    (``+trainer.learning_rate=1``) is named as unknown; the training dataset's task and file are checked as
    ``task.*`` is for ``examples/sorl/train.py``; ``device`` keys parse and exist; two learning rates are refused,
    and so is a dataset, validation dataset or env of another task than ``task_name``.
    TorchRL's own groups (``loss=fql``, ``trainer=fql``, ``logger``, ...) are TorchRL's to check.

    >>> validate_native_config(OmegaConf.create({"trainer": {"_target_": _TARGETS + "make_sorl_trainer", "tau": 2}}))
    Traceback (most recent call last):
    ...
    torchrl_sorl.trainer.config_schema.ConfigError: invalid TorchRL-native training config (1 problem(s)):
      trainer.tau=2: allowed: a number in (0, 1]
    """
    problems: list[str] = []
    for name in cfg:
        node = cfg._get_node(name)  # unresolved: a group's interpolations are resolved below, one group at a time
        target = node.get("_target_") if OmegaConf.is_dict(node) else None
        schema = NATIVE_RULES.get(target)
        if schema is None:
            continue
        try:
            values = OmegaConf.to_container(node, resolve=True)
        except OmegaConfBaseException as err:
            problems.append(f"{name}: {err}")
            continue
        found = _group_problems(f"{name}.", node, values, schema)
        device = values.get("device")
        if device is not None and not found:
            found += [f"{name}.{p}" for p in [_device_problem(str(device))] if p]
        if not found and target in MOUNTS["dataset"] and values.get("split") == "train":
            found += _task_problems(values, f"{name}.")
        if not found and target in MOUNTS["trainer"]:
            found += _learning_rate_problems(name, values)
        task = cfg.get("task_name")
        if not found and target in (*MOUNTS["dataset"], *MOUNTS["env"]) and task and values.get("name") != task:
            found.append(f"{name}.name={values.get('name')!r}: another task than task_name={task!r}; the run would "
                         "train, validate or evaluate on another task than its name and folder say; allowed: "
                         "${task_name} (task=<task> sets it)")
        problems += found
    _raise(problems, "TorchRL-native training")


def _learning_rate_problems(name: str, trainer: Mapping[str, Any]) -> list[str]:
    """With an ``optimizer`` group the learning rate is the optimizer's; a ``trainer.lr`` that says otherwise would
    be silently ignored, so two different values are refused (the native config derives one from the other)."""
    optimizer = trainer.get("optimizer")
    if not isinstance(optimizer, Mapping) or "lr" not in optimizer or float(optimizer["lr"]) == float(trainer["lr"]):
        return []
    return [f"{name}.lr={trainer['lr']!r} and optimizer.lr={optimizer['lr']!r}: two learning rates; with an "
            f"optimizer group the update uses optimizer.lr (set {name}.lr only with optimizer=null)"]

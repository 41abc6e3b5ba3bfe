"""One schema for the trainer's and the evaluator's composed configs, checked before any data is touched.

:func:`validate_train_config` runs first in :func:`~torchrl_sorl.trainer.loop.train`: every key the run reads
(and no other), its type and range, powers of two where a shortcut model needs them, the device, optional
dependencies, the task and its dataset file, and every directory the run will write. All problems are reported
at once in one :class:`ConfigError`, one line each: key, value, what is allowed. ``docs/validation.md`` lists
what is checked where.
"""

from __future__ import annotations

import importlib.util
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from torchrl_sorl.data import OGBenchName
from torchrl_sorl.evaluation import ogbench_env_id
from torchrl_sorl.trainer.builders import GENERATABLE_PREFIXES, dataset_path
from torchrl_sorl.trainer.methods import method_name

__all__ = ["ConfigError", "flatten", "one_step_problem", "validate_evaluate_config", "validate_train_config",
           "writable_dir_problem"]


class ConfigError(ValueError):
    """A configuration the run refuses; the message names every bad key, its value and what is allowed."""


@dataclass(frozen=True)
class Rule:
    """What one config key accepts: ``test(value)`` and the words for it; ``optional`` keys may be absent."""

    allowed: str
    test: Callable[[Any], bool]
    optional: bool = False


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def integer(minimum: int) -> Rule:
    """An int (not a bool) ``>= minimum``.

    >>> integer(1).test(0), integer(1).test(3)
    (False, True)
    """
    return Rule(f"an integer >= {minimum}", lambda v: _is_int(v) and v >= minimum)


def number(low: float, high: float = math.inf, *, low_open: bool = False) -> Rule:
    """A finite int or float in ``[low, high]`` (``(low, high]`` with ``low_open``).

    >>> number(0, 1, low_open=True).allowed
    'a number in (0, 1]'
    """
    bracket = "(" if low_open else "["
    text = f"a number in {bracket}{low:g}, {high:g}]" if high < math.inf else f"a number {'>' if low_open else '>='} {low:g}"
    return Rule(text, lambda v: _is_number(v) and (v > low if low_open else v >= low) and v <= high)


def power_of_two(minimum: int = 1) -> Rule:
    """An int power of two ``>= minimum`` (Euler step counts of a shortcut model).

    >>> power_of_two().test(8), power_of_two().test(6)
    (True, False)
    """
    return Rule(f"a power of two >= {minimum} ({minimum}, {2 * minimum}, {4 * minimum}, ...)",
                lambda v: _is_int(v) and v >= minimum and v & (v - 1) == 0)


def choice(*values: Any) -> Rule:
    """One of ``values``.

    >>> choice("mean", "min").allowed
    "one of 'mean', 'min'"
    """
    return Rule("one of " + ", ".join(map(repr, values)), lambda v: v in values)


def list_of(item: Rule, *, nonempty: bool = True) -> Rule:
    """A list whose every element passes ``item``."""
    text = f"a {'non-empty ' if nonempty else ''}list, each element {item.allowed}"
    return Rule(text, lambda v: isinstance(v, list) and (bool(v) or not nonempty) and all(map(item.test, v)))


def nullable(rule: Rule) -> Rule:
    """``null`` or what ``rule`` accepts."""
    return Rule(f"null or {rule.allowed}", lambda v: v is None or rule.test(v), rule.optional)


def optional(rule: Rule) -> Rule:
    """``rule``, and the key may be absent."""
    return Rule(rule.allowed, rule.test, optional=True)


BOOLEAN = Rule("true or false", lambda v: isinstance(v, bool))
STRING = Rule("a non-empty string", lambda v: isinstance(v, str) and bool(v))
POSITIVE = integer(1)
STEP_COUNTS = list_of(power_of_two())

SWEEP = {
    "enabled": BOOLEAN,
    "num_steps": STEP_COUNTS,
    "num_samples": list_of(POSITIVE),
    "num_episodes": POSITIVE,
}

TRAIN = {
    "seed": integer(0),
    "device": STRING,
    "resume": BOOLEAN,
    "overwrite": BOOLEAN,
    "output_dir": STRING,
    "loss.name": choice("sorl", "fql"),
    "optim.lr": number(0, low_open=True),
    "optim.grad_clip_norm": nullable(number(0, low_open=True)),
    "optim.tau": number(0, 1, low_open=True),
    "optim.batch_size": POSITIVE,
    "optim.gradient_steps": POSITIVE,
    "optim.optimizer": choice("reference", "separate"),
    "replay_buffer.storage": choice("memory", "memmap", "device"),
    "eval.interval": integer(0),
    "eval.final": BOOLEAN,
    "eval.num_episodes": POSITIVE,
    "eval.num_envs": POSITIVE,
    "eval.num_steps": Rule(f"{power_of_two().allowed}, or {STEP_COUNTS.allowed}",
                           lambda v: power_of_two().test(v) or STEP_COUNTS.test(v)),
    "eval.num_samples": POSITIVE,
    "eval.video": BOOLEAN,
    "eval.video_max_steps": POSITIVE,
    **{f"eval.sweep.{key}": rule for key, rule in SWEEP.items()},
    "checkpoint.interval": integer(0),
    "checkpoint.keep_last": POSITIVE,
    "checkpoint.fingerprint_rows": nullable(POSITIVE),
    "compile.enabled": BOOLEAN,
    "compile.fused": optional(BOOLEAN),
    "compile.precision": optional(choice("fp32", "bf16")),
    "compile.cudagraph": optional(BOOLEAN),
    "logger.backend": nullable(choice("", "csv", "tensorboard", "wandb", "mlflow")),
    "logger.project_name": STRING,
    "logger.exp_name": nullable(STRING),
    "logger.log_interval": POSITIVE,
    "logger.validation_interval": integer(0),
    "logger.progress": BOOLEAN,
    "network.actor_hidden": list_of(POSITIVE, nonempty=False),
    "network.actor_layer_norm": BOOLEAN,
    "network.critic_hidden": list_of(POSITIVE, nonempty=False),
    "network.critic_layer_norm": BOOLEAN,
    "task_id": POSITIVE,
    "task.name": STRING,
    "task.dataset_dir": STRING,
    "task.download": BOOLEAN,
    "task.generate.enabled": optional(BOOLEAN),
    "task.generate.num_episodes": optional(nullable(POSITIVE)),
    "task.generate.max_episode_steps": optional(nullable(POSITIVE)),
    "task.generate.seed": optional(integer(0)),
    "task.generate.num_workers": optional(POSITIVE),
}

#: The ``loss`` block's keys, by ``loss.name`` (conf/loss/<name>.yaml).
LOSSES = {
    "sorl": {
        "loss.discount": number(0, 1),
        "loss.q_agg": choice("mean", "min"),
        "loss.q_loss_coef": number(0),
        "loss.bc_flow_coef": number(0),
        "loss.consistency_coef": number(0),
        "loss.denoise_timesteps": power_of_two(2),
        "loss.max_k_backprop": power_of_two(),
        "loss.normalize_q_loss": BOOLEAN,
        "loss.detach_next_action": BOOLEAN,
        "loss.num_qvalue_nets": POSITIVE,
    },
    "fql": {
        "loss.discount": number(0, 1),
        "loss.q_agg": choice("mean", "min"),
        "loss.alpha": number(0),
        "loss.flow_steps": POSITIVE,
        "loss.normalize_q_loss": BOOLEAN,
        "loss.num_qvalue_nets": POSITIVE,
    },
}

EVALUATE = {
    "checkpoint": STRING,
    "seed": integer(0),
    "device": STRING,
    "output_dir": STRING,
    "num_envs": POSITIVE,
    **{f"sweep.{key}": rule for key, rule in SWEEP.items()},
}

#: Python modules each logger backend needs (``torchrl.record.loggers`` imports them only when used).
LOGGER_MODULES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def flatten(cfg: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings as ``{"a.b": value}``.

    >>> flatten({"optim": {"lr": 1e-3}, "seed": 0})
    {'optim.lr': 0.001, 'seed': 0}
    """
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def _unknown(key: str, schema: Mapping[str, Rule]) -> str:
    group = key.rpartition(".")[0]
    known = sorted(k for k in schema if k.rpartition(".")[0] == group)
    return f"{key}: unknown key (allowed here: {', '.join(known) or 'none'})"


def _schema_problems(flat: Mapping[str, Any], schema: Mapping[str, Rule]) -> list[str]:
    problems = [_unknown(key, schema) for key in flat if key not in schema]
    for key, rule in schema.items():
        if key not in flat:
            if not rule.optional:
                problems.append(f"{key}: missing (allowed: {rule.allowed})")
        elif not rule.test(flat[key]):
            problems.append(f"{key}={flat[key]!r}: allowed: {rule.allowed}")
    return problems


def _device_problem(device: str) -> str | None:
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as err:
        return f"device={device!r}: not a torch device ({err})"
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if (parsed.index or 0) >= count:
            return f"device={device!r}: allowed: 'cpu' or a CUDA device, and this machine has {count} CUDA device(s)"
    elif parsed.type == "mps" and not torch.backends.mps.is_available():
        return f"device={device!r}: MPS is not available on this machine"
    elif parsed.type not in ("cpu", "cuda", "mps"):
        return f"device={device!r}: allowed: 'cpu', 'cuda[:i]' or 'mps'"
    return None


def writable_dir_problem(path: Path) -> str | None:
    """Why ``path`` cannot be used as a writable directory (created if absent), or ``None`` if it can.

    >>> import tempfile
    >>> writable_dir_problem(Path(tempfile.mkdtemp()) / "a" / "b") is None
    True
    """
    path = Path(path).expanduser()
    if path.exists():
        if not path.is_dir():
            return f"{path} exists and is not a directory"
        return None if os.access(path, os.W_OK | os.X_OK) else f"{path} is not writable"
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return f"{ancestor} is a file, so {path} cannot be created"
    return None if os.access(ancestor, os.W_OK | os.X_OK) else f"{ancestor} is not writable, so {path} cannot be created"


def _output_problems(key: str, out_dir: Path, subdirs: list[str]) -> list[str]:
    found = [writable_dir_problem(out_dir)] + [writable_dir_problem(out_dir / sub) for sub in subdirs]
    return [f"{key}={str(out_dir)!r}: {problem}" for problem in found if problem]


def _task_problems(task: Mapping[str, Any]) -> list[str]:
    try:
        dataset = OGBenchName.parse(task["name"]).dataset
        ogbench_env_id(task["name"])
    except ValueError as err:
        return [f"task.name={task['name']!r}: allowed: an OGBench single-task name ({err})"]
    path = dataset_path(task)
    generate = bool((task.get("generate") or {}).get("enabled", False))
    if path.is_dir():
        return [f"task.dataset_dir={task['dataset_dir']!r}: the dataset path {path} is a directory, not an .npz file"]
    if path.is_file():
        return []
    if generate and not dataset.startswith(GENERATABLE_PREFIXES):
        return [f"task.generate.enabled=True: {dataset} cannot be generated here (its data comes from trained "
                f"experts; allowed for {', '.join(GENERATABLE_PREFIXES)}); set task.download=true or put "
                f"{path.name} in {path.parent}"]
    if not (generate or task["download"]):
        return [f"task.dataset_dir={task['dataset_dir']!r}: {path} does not exist; put the file there, set "
                "task.download=true (online) or task.generate.enabled=true"]
    problem = writable_dir_problem(path.parent)
    return [f"task.dataset_dir={task['dataset_dir']!r}: {problem}"] if problem else []


def _raise(problems: list[str], what: str) -> None:
    if problems:
        raise ConfigError(f"invalid {what} config ({len(problems)} problem(s)):\n  " + "\n  ".join(problems))


def one_step_problem(key: str, value: Any) -> str | None:
    """Why ``value`` is not a step count FQL accepts (only M = 1: it acts with its one-step policy), or ``None``.

    >>> one_step_problem("eval.sweep.num_steps", [1]) is None
    True
    >>> one_step_problem("eval.num_steps", [1, 2])
    'eval.num_steps=[1, 2]: loss=fql acts with its one-step policy, so M has no meaning; allowed: [1]'
    """
    if value in (1, [1]):
        return None
    return f"{key}={value!r}: loss=fql acts with its one-step policy, so M has no meaning; allowed: [1]"


def _fql_problems(cfg: Mapping[str, Any]) -> list[str]:
    """FQL acts in one step (M = 1 only) and has no compiled or fused update."""
    steps = {"eval.num_steps": cfg["eval"]["num_steps"], "eval.sweep.num_steps": cfg["eval"]["sweep"]["num_steps"]}
    problems = [p for p in (one_step_problem(key, value) for key, value in steps.items()) if p]
    fast = {f"compile.{k}": v for k, v in cfg["compile"].items() if k in ("enabled", "fused", "cudagraph") and v}
    if cfg["compile"].get("precision", "fp32") != "fp32":
        fast["compile.precision"] = cfg["compile"]["precision"]
    problems += [f"{key}={value!r}: not available with loss=fql (allowed: false / fp32)" for key, value in fast.items()]
    return problems


def validate_train_config(cfg: Mapping[str, Any]) -> None:
    """Raise :class:`ConfigError` listing every problem of a composed training config (nothing is written).

    >>> validate_train_config({"seed": -1})
    Traceback (most recent call last):
    ...
    torchrl_sorl.trainer.config_schema.ConfigError: invalid training config (...
    """
    name = method_name(cfg.get("loss") or {})
    problems = _schema_problems(flatten(cfg), {**TRAIN, **LOSSES.get(name, {})})
    if problems:  # the checks below read the values the schema has vetted
        _raise(problems, "training")
    problems = _fql_problems(cfg) if name == "fql" else []
    problems += [p for p in [_device_problem(cfg["device"])] if p]
    if cfg["resume"] and cfg["overwrite"]:
        problems.append("resume=True and overwrite=True: allowed: at most one of them")
    backend = cfg["logger"]["backend"]
    module = LOGGER_MODULES.get(backend or "")
    if module and importlib.util.find_spec(module) is None:
        problems.append(f"logger.backend={backend!r}: needs the {module!r} package, which is not installed")
    if cfg["eval"]["video"] and importlib.util.find_spec("PIL") is None:
        problems.append("eval.video=True: needs Pillow (pip install pillow), which is not installed")
    subdirs = ["checkpoints", "scaling"] + (["logs"] if backend else []) + (["videos"] if cfg["eval"]["video"] else [])
    fast = cfg["compile"]
    if not fast.get("fused", False) and (fast.get("precision", "fp32") != "fp32" or fast.get("cudagraph", False)):
        problems.append("compile.precision=bf16 and compile.cudagraph=true: allowed only with compile.fused=true")
    if fast.get("cudagraph", False) and not str(cfg["device"]).startswith("cuda"):
        problems.append(f"compile.cudagraph=true: allowed only on a CUDA device, device={cfg['device']!r}")
    problems += _output_problems("output_dir", Path(cfg["output_dir"]), subdirs)
    problems += _task_problems(cfg["task"])
    _raise(problems, "training")


def validate_evaluate_config(cfg: Mapping[str, Any]) -> None:
    """Raise :class:`ConfigError` listing every problem of a composed ``conf/evaluate.yaml`` config.

    >>> validate_evaluate_config({"checkpoint": "missing.pt"})
    Traceback (most recent call last):
    ...
    torchrl_sorl.trainer.config_schema.ConfigError: invalid evaluation config (...
    """
    problems = _schema_problems(flatten(cfg), EVALUATE)
    if problems:
        _raise(problems, "evaluation")
    problems = [p for p in [_device_problem(cfg["device"])] if p]
    if not Path(cfg["checkpoint"]).expanduser().is_file():
        problems.append(f"checkpoint={cfg['checkpoint']!r}: allowed: an existing checkpoint file (step_*.pt)")
    problems += _output_problems("output_dir", Path(cfg["output_dir"]), [])
    _raise(problems, "evaluation")

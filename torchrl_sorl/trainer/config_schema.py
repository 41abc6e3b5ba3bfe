"""Every setting of the trainer and the evaluator, declared once, and the check of their composed configs.

Each setting is one dataclass field (:func:`setting`: name, type, default, a one-line doc and its
:class:`Rule`); where the Python API has the default (``SORLLoss.__init__``, ``SORLUpdater.__init__``,
``make_fql_loss``, the networks) the field reads it from the signature (:func:`default_of`). The dataclasses'
defaults are stored in Hydra's ConfigStore (group ``torchrl_sorl``: ``train``, ``evaluate``, ``loss_sorl``,
``loss_fql``) as plain values that ``conf/`` lists in its defaults, so its YAML holds only what an environment
or a method changes; the TorchRL-native configs (:mod:`torchrl_sorl.trainer.torchrl_configs`) inherit the same
dataclasses. Values are not type-checked by OmegaConf while composing (it stops at the first bad value): the
rules below check every key and report all problems together.

:func:`validate_train_config` runs first in :func:`~torchrl_sorl.trainer.loop.train`: every key the run reads
(and no other), its type and range, powers of two where a shortcut model needs them, the device, optional
dependencies, the task and its dataset file, and every directory the run will write. All problems are reported
at once in one :class:`ConfigError`, one line each: key, value, what is allowed. ``docs/validation.md`` lists
what is checked where.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import inspect
import math
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from omegaconf import MISSING, OmegaConf

from torchrl_sorl.acting import as_list
from torchrl_sorl.baselines import FQLUpdater, make_fql_loss
from torchrl_sorl.data import OGBenchName
from torchrl_sorl.data.ogbench import ogbench_env_id
from torchrl_sorl.export import ADAPTIVE_NOT_EXPORTED, FORMATS
from torchrl_sorl.methods import METHODS, method_name, method_named
from torchrl_sorl.modules import ShortcutNet, make_sorl_critic
from torchrl_sorl.modules.adaptive import ADAPTIVE_FORMS, is_adaptive, step_entry
from torchrl_sorl.modules.verifier import DEFAULT_VERIFIER, FORMS, Verifier
from torchrl_sorl.objectives import SORLLoss
from torchrl_sorl.scaling import CALL_LATENCY_KEY, LATENCY_KEY
from torchrl_sorl.trainer.builders import GENERATABLE_PREFIXES, dataset_path, task_source
from torchrl_sorl.trainer.task_override import RENAMED, expand_task_overrides, register_task_options
from torchrl_sorl.update import SORLUpdater

__all__ = ["CONF_DIR", "ConfigError", "FQLLossSettings", "SORLLossSettings", "SweepSettings", "TrainSettings", "UpdateSettings",
           "check_settings", "default_of", "flatten", "register_configs", "setting", "validate_evaluate_config",
           "validate_export_config", "validate_train_config", "compose_train_config", "writable_dir_problem"]


class ConfigError(ValueError):
    """A configuration the run refuses; the message names every bad key, its value and what is allowed."""


@dataclass(frozen=True)
class Rule:
    """What one config key accepts: ``test(value)`` and the words for it; ``optional`` keys may be absent."""

    allowed: str
    test: Callable[[Any], bool]
    optional: bool = False
    explain: Callable[[Any], str | None] | None = None  # what exactly is wrong with a refused value


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def _is_verifier(value: Any) -> bool:
    try:
        Verifier.parse(value)
    except ValueError:
        return False
    return True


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


def list_of(item: Rule, *, nonempty: bool = True, distinct: bool = False) -> Rule:
    """A list whose every element passes ``item`` (``distinct``: no value twice, e.g. a sweep's grid, where a
    repeated value would run its cells twice and write duplicate rows).

    >>> list_of(POSITIVE, distinct=True).test([1, 1]), list_of(POSITIVE).test([1, 1])
    (False, True)
    """
    text = f"a {'non-empty ' if nonempty else ''}list{' of distinct values' if distinct else ''}, each element {item.allowed}"

    def test(value: Any) -> bool:
        return (isinstance(value, list) and (bool(value) or not nonempty) and all(map(item.test, value))
                and (not distinct or len(set(map(repr, value))) == len(value)))

    return Rule(text, test)


def nullable(rule: Rule) -> Rule:
    """``null`` or what ``rule`` accepts."""
    return Rule(f"null or {rule.allowed}", lambda v: v is None or rule.test(v), rule.optional)


def optional(rule: Rule) -> Rule:
    """``rule``, and the key may be absent."""
    return Rule(rule.allowed, rule.test, optional=True)


BOOLEAN = Rule("true or false", lambda v: isinstance(v, bool))
STRING = Rule("a non-empty string", lambda v: isinstance(v, str) and bool(v))
POSITIVE = integer(1)
STEP_COUNTS = list_of(power_of_two(), distinct=True)
VERIFIER = Rule(FORMS, _is_verifier)


def _step_entry_problem(value: Any) -> str | None:
    try:
        step_entry(value)
    except (TypeError, ValueError) as error:
        return str(error)
    return None


def _step_entries_problem(value: Any) -> str | None:
    if not isinstance(value, list):
        return None
    return next((f"entry {entry!r}: {p}" for entry in value for p in [_step_entry_problem(entry)] if p), None)


#: ``sweep.num_steps``: fixed M's and adaptive rules (:func:`~torchrl_sorl.modules.adaptive.step_entry`, the one
#: parser of an entry; a malformed one is named with what is wrong with it).
STEP_ENTRIES = Rule(f"a non-empty list of distinct values, each element {power_of_two().allowed} or {ADAPTIVE_FORMS}",
                    lambda v: (isinstance(v, list) and bool(v) and not any(map(_step_entry_problem, v))
                               and len(set(map(repr, v))) == len(v)),
                    explain=_step_entries_problem)
STEP_ENTRY_OR_ENTRIES = Rule(f"{power_of_two().allowed}, an adaptive rule, or {STEP_ENTRIES.allowed}",
                             lambda v: _step_entry_problem(v) is None or STEP_ENTRIES.test(v),
                             explain=lambda v: _step_entries_problem(v) if isinstance(v, list) else _step_entry_problem(v))
STEP_COUNT_OR_COUNTS = Rule(f"{power_of_two().allowed}, or {STEP_COUNTS.allowed}",
                            lambda v: power_of_two().test(v) or STEP_COUNTS.test(v))


def setting(default: Any, rule: Rule, doc: str) -> Any:
    """A dataclass field declaring one config key: its default, its check and a one-line doc.

    >>> fields(SweepSettings)[0].metadata["doc"]
    'run the M x best-of-N sweep after training'
    """
    metadata = {"rule": rule, "doc": doc}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: copy.deepcopy(default), metadata=metadata)
    return field(default=default, metadata=metadata)


def default_of(func: Callable[..., Any], name: str) -> Any:
    """The default of ``func``'s argument ``name`` (a setting's default is the Python API's, never a second copy).

    >>> default_of(SORLLoss, "q_loss_coef")
    100.0
    """
    value = inspect.signature(func).parameters[name].default
    return list(value) if isinstance(value, tuple) else value


def group(cls: type) -> Any:
    """A dataclass field holding the nested group ``cls``."""
    return field(default_factory=cls)


@dataclass
class UpdateSettings:
    """How SORL updates: the same names and defaults (:class:`~torchrl_sorl.trainer.SORLUpdater`'s) in
    ``examples/sorl/train.py``'s ``optim`` group and in ``trainer=sorl`` of the TorchRL-native path."""

    optimizer_mode: str = setting(default_of(SORLUpdater, "optimizer"), choice("reference", "separate"),
                                  "separate: one Adam per network; reference: the authors' one Adam over both")
    lr: float = setting(default_of(SORLUpdater, "lr"), number(0, 1, low_open=True),
                        "Adam's learning rate; Adam moves each weight by about lr a step, so above 1 is refused")
    grad_clip_norm: float | None = setting(default_of(SORLUpdater, "grad_clip_norm"),
                                           nullable(number(0, low_open=True)), "gradient norm clip; null: none")
    tau: float = setting(default_of(SORLUpdater, "tau"), number(0, 1, low_open=True), "target-network averaging")
    gradient_steps: int = setting(1_000_000, POSITIVE, "offline gradient updates")


@dataclass
class SORLLossSettings:
    """``loss=sorl``: :class:`~torchrl_sorl.SORLLoss`'s settings (its signature's defaults) and the TD discount.

    Both entry paths read this one declaration (``conf/`` through the stored ``torchrl_sorl/loss_sorl`` and
    ``loss=sorl`` of the TorchRL-native path through :class:`~torchrl_sorl.trainer.torchrl_configs.SORLLossConfig`)."""

    discount: float = setting(0.99, number(0, 1), "the TD target's discount (the TD(0) estimator's gamma)")
    q_agg: str = setting(default_of(SORLLoss, "q_agg"), choice("mean", "min"), "the TD target's aggregation")
    q_loss_coef: float = setting(default_of(SORLLoss, "q_loss_coef"), number(0), "weight of the normalised Q term")
    bc_flow_coef: float = setting(default_of(SORLLoss, "bc_flow_coef"), number(0), "weight of flow matching")
    consistency_coef: float = setting(default_of(SORLLoss, "consistency_coef"), number(0),
                                      "weight of the self-consistency term")
    denoise_timesteps: int = setting(default_of(SORLLoss, "denoise_timesteps"), power_of_two(2),
                                     "the finest step count of the shortcut ladder")
    max_k_backprop: int = setting(default_of(SORLLoss, "max_k_backprop"), power_of_two(),
                                  "Euler steps the Q term back-propagates through")
    normalize_q_loss: bool = setting(default_of(SORLLoss, "normalize_q_loss"), BOOLEAN,
                                     "divide the Q term by the batch's mean |Q|")
    detach_next_action: bool = setting(default_of(SORLLoss, "detach_next_action"), BOOLEAN,
                                       "false: the TD target's gradient reaches the actor (the reference)")
    num_qvalue_nets: int = setting(default_of(make_sorl_critic, "num_qvalue_nets"), POSITIVE, "critics")


@dataclass
class FQLLossSettings:
    """``loss=fql``: :func:`~torchrl_sorl.baselines.make_fql_loss`'s settings (its signature's defaults)."""

    discount: float = setting(default_of(make_fql_loss, "discount"), number(0, 1), "the TD target's discount")
    q_agg: str = setting(default_of(make_fql_loss, "q_agg"), choice("mean", "min"), "the TD target's aggregation")
    alpha: float = setting(default_of(make_fql_loss, "alpha"), number(0), "distillation weight")
    flow_steps: int = setting(default_of(make_fql_loss, "flow_steps"), POSITIVE, "Euler steps of the BC flow")
    normalize_q_loss: bool = setting(default_of(make_fql_loss, "normalize_q_loss"), BOOLEAN,
                                     "divide the Q term by the batch's mean |Q|")
    num_qvalue_nets: int = setting(default_of(make_fql_loss, "num_qvalue_nets"), POSITIVE, "critics")


@dataclass
class OptimSettings(UpdateSettings):
    """``optim``: the update's settings and the batch size."""

    batch_size: int = setting(256, POSITIVE, "transitions per update")


@dataclass
class SweepSettings:
    """``eval.sweep`` (and ``conf/evaluate.yaml``'s ``sweep``): the test-time scaling grid."""

    enabled: bool = setting(True, BOOLEAN, "run the M x best-of-N sweep after training")
    num_steps: list[Any] = setting([1, 2, 4, 8, 16], STEP_ENTRIES, "the Euler step counts M, and adaptive rules adaptive:<rule>:<tol> (torchrl_sorl.modules.adaptive; evaluated at N = 1 only)")
    num_samples: list[int] = setting([1, 4, 16, 32], list_of(POSITIVE, distinct=True), "the best-of-N sample counts N")
    num_episodes: int = setting(50, POSITIVE, "episodes per cell")
    verifier: str = setting(DEFAULT_VERIFIER, VERIFIER, "best-of-N's ranking rule: argmax (the authors'), lcb:<beta>, margin:<fraction>, consensus:<weight> or improve:<beta> (torchrl_sorl.modules.verifier)")


@dataclass
class EvalSettings:
    """``eval``: evaluation during and after training."""

    interval: int = setting(100_000, integer(0), "updates between evaluations; 0: none")
    final: bool = setting(True, BOOLEAN, "evaluate after the last update")
    num_episodes: int = setting(50, POSITIVE, "episodes per evaluation")
    num_envs: int = setting(10, POSITIVE, "parallel simulator copies")
    num_steps: list[Any] = setting([1, 2, 4, 8], STEP_ENTRY_OR_ENTRIES, "Euler steps M, each evaluated; an entry may be an adaptive rule adaptive:<rule>:<tol> (torchrl_sorl.modules.adaptive; needs num_samples=1)")
    num_samples: int = setting(1, POSITIVE, "best-of-N")
    video: bool = setting(False, BOOLEAN, "one final episode as a GIF in <output_dir>/videos")
    video_max_steps: int = setting(300, POSITIVE, "the video's episode length limit")
    sweep: SweepSettings = group(SweepSettings)


@dataclass
class ReplayBufferSettings:
    """``replay_buffer``: where the dataset lives."""

    storage: str = setting("memory", choice("memory", "memmap", "device"), "RAM, a disk memmap or the device")


@dataclass
class CheckpointSettings:
    """``checkpoint``: step checkpoints."""

    interval: int = setting(50_000, integer(0), "updates between checkpoints; 0: only the last")
    keep_last: int = setting(3, POSITIVE, "checkpoints kept")
    fingerprint_rows: int | None = setting(None, nullable(POSITIVE), "rows hashed into the dataset's identity; null: all")


@dataclass
class CompileSettings:
    """``compile``: the update's fast paths (``docs/fast_path.md``), :class:`~torchrl_sorl.trainer.SORLUpdater`'s."""

    enabled: Any = setting("auto", choice(True, False, "auto"), "torch.compile the update; auto (this trainer's default; SORLUpdater's own is false): when the run's updates, timed eager for the first 20, would save more than a cold compile costs (compiling.compile_pays, logged)")
    cache_dir: str | None = setting("${output_dir}/compile_cache", optional(nullable(STRING)), "where torch.compile keeps its caches (inductor, Triton), so a resumed, requeued or next job warms from them; null: torch's default (the system's temporary folder)")
    fused: Any = setting(default_of(SORLUpdater, "fused"), optional(choice(True, False, "auto")),
                         "the update on plain tensors: auto (where the networks allow), true (required), false")
    precision: str = setting(default_of(SORLUpdater, "precision"), optional(choice("fp32", "bf16", "auto")),
                             "bf16: autocast with fp32 weights (needs fused); auto: bf16 only where the hardware has bf16 units, else fp32 (said once)")
    cudagraph: bool = setting(default_of(SORLUpdater, "cudagraph"), optional(BOOLEAN),
                              "capture the update in CUDA graphs (CUDA only; needs fused)")


@dataclass
class LoggerSettings:
    """``logger``: TorchRL's loggers."""

    backend: str | None = setting("csv", nullable(choice("", "csv", "tensorboard", "wandb", "mlflow")),
                                  "csv, tensorboard, wandb, mlflow or \"\" (none)")
    project_name: str = setting("torchrl_sorl", STRING, "the wandb project")
    exp_name: str | None = setting(None, nullable(STRING), "null: generated from method and task")
    log_interval: int = setting(1000, POSITIVE, "updates between logged metrics")
    validation_interval: int = setting(25_000, integer(0), "updates between -val losses; 0: none")
    progress: bool = setting(True, BOOLEAN, "a progress bar")


@dataclass
class NetworkSettings:
    """``network``: the actor's and the critics' MLPs (defaults: the reference's, from the modules' signatures)."""

    actor_hidden: list[int] = setting(default_of(ShortcutNet, "hidden_sizes"), list_of(POSITIVE, nonempty=False),
                                      "the actor's hidden widths")
    actor_layer_norm: bool = setting(default_of(ShortcutNet, "layer_norm"), BOOLEAN, "LayerNorm in the actor")
    critic_hidden: list[int] = setting(default_of(make_sorl_critic, "hidden_sizes"),
                                       list_of(POSITIVE, nonempty=False), "each critic's hidden widths")
    critic_layer_norm: bool = setting(default_of(make_sorl_critic, "layer_norm"), BOOLEAN, "LayerNorm in the critics")


@dataclass
class GenerateSettings:
    """``task.generate``: make a missing dataset locally with OGBench's oracles."""

    enabled: bool = setting(False, optional(BOOLEAN), "generate the dataset when its file is missing")
    num_episodes: int | None = setting(None, optional(nullable(POSITIVE)), "null: OGBench's default")
    max_episode_steps: int | None = setting(None, optional(nullable(POSITIVE)), "null: OGBench's default")
    seed: int = setting(0, optional(integer(0)), "the generator's seed")
    num_workers: int = setting(1, optional(POSITIVE), "generator processes")
    noise: float | None = setting(None, optional(nullable(number(0))), "the oracles' action noise; null: OGBench's (0.5 pointmaze, 0.1 manipulation)")


@dataclass
class TaskSettings:
    """``task``: the OGBench task and its dataset (``conf/ogbench/<environment>.yaml`` sets them)."""

    source: str = setting("ogbench", optional(choice("ogbench", "minari", "arrays")), "where the data comes from: ogbench (an OGBench single task, official or generated file), minari (task.name: a Minari dataset id or directory, evaluated in the environment it recovers; dataset=minari), arrays (task.name: a .npz of transition arrays, evaluated in the gymnasium env task.env; dataset=arrays)")
    name: str = setting(MISSING, STRING, "the OGBench single-task name; source=minari: the Minari dataset id or directory; source=arrays: the .npz file")
    env: str | None = setting(None, optional(nullable(STRING)), "source=arrays: the registered gymnasium env id to evaluate in")
    dataset_dir: str = setting("~/.ogbench/data", STRING, "the directory of the dataset files")
    download: bool = setting(False, BOOLEAN, "fetch a missing official file")
    generate: GenerateSettings = group(GenerateSettings)


@dataclass
class TrainSettings:
    """``examples/sorl/train.py``'s config (``conf/config.yaml``), less the ``loss`` group."""

    seed: int = setting(0, integer(0), "the run's seed")
    device: str = setting("cpu", STRING, "a torch device")
    resume: bool = setting(False, BOOLEAN, "continue from the latest checkpoint in output_dir")
    overwrite: bool = setting(False, BOOLEAN, "delete an earlier run's checkpoints in output_dir")
    output_dir: str = setting("${hydra:runtime.output_dir}", STRING, "the run's directory")
    task_id: int = setting(1, POSITIVE, "the OGBench task number")
    demo_name: str | None = setting(None, nullable(STRING), "the named demo this run is (+demo=<name> sets it, conf/demo/): the settings it fixes may not be changed; null: your own setting")
    task: TaskSettings = group(TaskSettings)
    optim: OptimSettings = group(OptimSettings)
    replay_buffer: ReplayBufferSettings = group(ReplayBufferSettings)
    eval: EvalSettings = group(EvalSettings)
    checkpoint: CheckpointSettings = group(CheckpointSettings)
    compile: CompileSettings = group(CompileSettings)
    logger: LoggerSettings = group(LoggerSettings)
    network: NetworkSettings = group(NetworkSettings)


@dataclass
class EvaluateSettings:
    """``examples/sorl/evaluate.py``'s config (``conf/evaluate.yaml``)."""

    checkpoint: str = setting(MISSING, STRING, "a checkpoint (checkpoints/checkpoint-<step>), a run's checkpoints directory (its newest), or a policy file of examples/sorl/export.py (its own M x N cell)")
    seed: int = setting(0, integer(0), "the sweep's seed")
    device: str = setting("cpu", STRING, "a torch device")
    output_dir: str = setting("${hydra:runtime.output_dir}", STRING, "where the report goes")
    overwrite: bool = setting(False, optional(BOOLEAN), "replace a scaling report output_dir already holds (else refused)")
    num_envs: int = setting(10, POSITIVE, "parallel simulator copies")
    sweep: SweepSettings = group(SweepSettings)


@dataclass
class ExportSettings:
    """``examples/sorl/export.py``'s config (``conf/export.yaml``): a checkpoint's policy at a fixed (M, N), one file."""

    checkpoint: str = setting(MISSING, STRING, "a checkpoint (checkpoints/checkpoint-<step>) or a run's checkpoints directory (its newest)")
    num_steps: int = setting(1, power_of_two(), "the Euler steps M the policy is fixed at")
    num_samples: int = setting(1, POSITIVE, "best-of-N (N > 1: the Q ensemble goes inside the file)")
    verifier: str = setting(DEFAULT_VERIFIER, optional(VERIFIER), "best-of-N's ranking rule inside the file (N > 1; as sweep.verifier)")
    format: str = setting("pt2", choice(*FORMATS), "pt2: AOTInductor package; program: torch.export program; onnx: ONNX")
    output: str = setting(MISSING, STRING, "the file to write (ending in .pt2 for format=pt2)")
    noise_input: bool = setting(True, BOOLEAN, "the sampler's noise is an input (callers can fix it); false: drawn inside")
    threads: int | None = setting(None, nullable(POSITIVE), "format=pt2: threads of its compiled kernels (null: torch's count; 1: fastest at batch 1 on a busy 2-core CPU)")
    budget_ms: float | None = setting(None, optional(nullable(number(0, low_open=True))), "pick (M, N) from report=: the fixed cell with the highest success whose latency fits (num_steps / num_samples then unused); null: num_steps / num_samples")
    report: str | None = setting(None, optional(nullable(STRING)), "with budget_ms: a scaling report's CSV (scaling.csv of train.py or evaluate.py) of this checkpoint")
    budget_latency: str = setting(CALL_LATENCY_KEY, optional(choice(CALL_LATENCY_KEY, LATENCY_KEY)), "the report's latency column the budget reads: per call (median, on the sweep env's batch) or per state")


def rules(cls: type, prefix: str = "") -> dict[str, Rule]:
    """Every key of the settings dataclass ``cls`` (nested groups flattened) and its :class:`Rule`.

    >>> rules(SweepSettings, "eval.sweep.")["eval.sweep.num_episodes"].allowed
    'an integer >= 1'
    """
    out: dict[str, Rule] = {}
    for f in fields(cls):
        if "rule" in f.metadata:
            out[prefix + f.name] = f.metadata["rule"]
        else:
            out.update(rules(f.default_factory, f"{prefix}{f.name}."))
    return out


def settings_problems(cls: type, values: Mapping[str, Any], prefix: str = "") -> list[str]:
    """One line per key of ``values`` that ``cls`` does not declare or whose value its rule refuses."""
    return _schema_problems(flatten(values, prefix), rules(cls, prefix))


def check_settings(cls: type, values: Mapping[str, Any], prefix: str = "") -> None:
    """Raise :class:`ConfigError` listing every problem of ``values`` against ``cls`` (the TorchRL-native path's
    check, at instantiation)."""
    _raise(settings_problems(cls, values, prefix), "SORL")


TRAIN = {**rules(TrainSettings), "loss.name": choice(*METHODS)}
#: The ``loss`` block's keys, by ``loss.name``.
LOSSES = {"sorl": rules(SORLLossSettings, "loss."), "fql": rules(FQLLossSettings, "loss.")}
EVALUATE = rules(EvaluateSettings)
EXPORT = rules(ExportSettings)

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
    if key in RENAMED:
        return f"{key}: renamed {RENAMED[key]}"
    parent = key.rpartition(".")[0]
    known = sorted(k for k in schema if k.rpartition(".")[0] == parent)
    return f"{key}: unknown key (allowed here: {', '.join(known) or 'none'})"


def _schema_problems(flat: Mapping[str, Any], schema: Mapping[str, Rule]) -> list[str]:
    problems = [_unknown(key, schema) for key in flat if key not in schema]
    for key, rule in schema.items():
        if key not in flat:
            if not rule.optional:
                problems.append(f"{key}: missing (allowed: {rule.allowed})")
        elif not rule.test(flat[key]):
            reason = rule.explain(flat[key]) if rule.explain else None
            problems.append(f"{key}={flat[key]!r}: allowed: {rule.allowed}" + (f" ({reason})" if reason else ""))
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


def _task_problems(task: Mapping[str, Any], prefix: str = "task.") -> list[str]:
    """The task name, its dataset path and how the file will come (there, generated or downloaded); the
    problems name the keys under ``prefix`` (``task.``; the TorchRL-native path's ``dataset.``)."""
    keys = {key: prefix + key for key in ("name", "dataset_dir", "download")} | {"generate": f"{prefix}generate.enabled"}
    if task.get("env") is not None and task_source(task) != "arrays":
        return [f"{prefix}env={task['env']!r}: allowed only with task.source=arrays (an OGBench or Minari task "
                "brings its own environment)"]
    if task_source(task) == "minari":
        return _minari_problems(task, keys)
    if task_source(task) == "arrays":
        return _arrays_problems(task, keys, prefix)
    try:
        dataset = OGBenchName.parse(task["name"]).dataset
        ogbench_env_id(task["name"])
    except ValueError as err:
        return [f"{keys['name']}={task['name']!r}: allowed: an OGBench single-task name ({err})"]
    path = dataset_path(task)
    generate = bool((task.get("generate") or {}).get("enabled", False))
    where = f"{keys['dataset_dir']}={task['dataset_dir']!r}"
    if path.is_dir():
        return [f"{where}: the dataset path {path} is a directory, not an .npz file"]
    if path.is_file():
        return []
    if generate and not dataset.startswith(GENERATABLE_PREFIXES):
        return [f"{keys['generate']}=True: {dataset} cannot be generated here (its data comes from trained "
                f"experts; allowed for {', '.join(GENERATABLE_PREFIXES)}); set {keys['download']}=true or put "
                f"{path.name} in {path.parent}"]
    if not (generate or task["download"]):
        return [f"{where}: {path} does not exist; put the file there, set {keys['download']}=true (online) or "
                f"{keys['generate']}=true"]
    problem = writable_dir_problem(path.parent)
    return [f"{where}: {problem}"] if problem else []


def _minari_problems(task: Mapping[str, Any], keys: Mapping[str, str]) -> list[str]:
    """A Minari task: its dataset there (a directory, or an id under ``MINARI_DATASETS_PATH``) or to download; no
    generation (OGBench's oracles make OGBench data only)."""
    problems = []
    if (task.get("generate") or {}).get("enabled", False):
        problems.append(f"{keys['generate']}=True: generation makes OGBench data; allowed with a Minari task: false")
    name = str(task["name"])
    root = Path(os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")).expanduser()
    candidates = [Path(name).expanduser(), root / name]
    if not task["download"] and not any((c / "metadata.json").is_file() or (c / "data" / "metadata.json").is_file()
                                        for c in candidates):
        problems.append(f"{keys['name']}={name!r}: no Minari dataset there or under MINARI_DATASETS_PATH ({root}); "
                        f"allowed: a dataset directory (with metadata.json), a local dataset id, or "
                        f"{keys['download']}=true (online)")
    return problems


def _arrays_problems(task: Mapping[str, Any], keys: Mapping[str, str], prefix: str) -> list[str]:
    """A transition-arrays task: its ``.npz`` file there, a registered gymnasium env to evaluate in, no generation."""
    import gymnasium  # noqa: PLC0415

    problems = []
    if (task.get("generate") or {}).get("enabled", False):
        problems.append(f"{keys['generate']}=True: generation makes OGBench data; allowed with task.source=arrays: false")
    if not Path(str(task["name"])).expanduser().is_file():
        problems.append(f"{keys['name']}={task['name']!r}: no such file; allowed: a .npz of transition arrays "
                        "(observations, actions, rewards, next_observations, terminated)")
    env = task.get("env")
    if env is None or env not in gymnasium.registry:
        problems.append(f"{prefix}env={env!r}: allowed with task.source=arrays: a registered gymnasium env id")
    return problems


def _raise(problems: list[str], what: str) -> None:
    if problems:
        raise ConfigError(f"invalid {what} config ({len(problems)} problem(s)):\n  " + "\n  ".join(problems))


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
    method = method_named(name)
    problems = [p for p in [method.step_problem("eval.num_steps", cfg["eval"]["num_steps"])] if p]
    adaptive = [m for m in as_list(cfg["eval"]["num_steps"]) if is_adaptive(m)]
    if adaptive and cfg["eval"]["num_samples"] != 1 and not problems:
        problems.append(f"eval.num_steps={cfg['eval']['num_steps']!r}: adaptive entries act at N = 1 only, and "
                        f"eval.num_samples={cfg['eval']['num_samples']!r}; allowed: eval.num_samples=1")
    problems += method.sweep_problems(cfg["eval"]["sweep"], "eval.sweep.")
    problems += method.update_problems(cfg["compile"])
    problems += [p for p in [_device_problem(cfg["device"])] if p]
    if cfg["resume"] and cfg["overwrite"]:
        problems.append("resume=True and overwrite=True: allowed: at most one of them")
    backend = cfg["logger"]["backend"]
    module = LOGGER_MODULES.get(backend or "")
    if module and importlib.util.find_spec(module) is None:
        problems.append(f"logger.backend={backend!r}: needs the {module!r} package, which is not installed")
    if cfg["eval"]["video"] and task_source(cfg["task"]) != "ogbench":
        problems.append(f"eval.video=True: videos are recorded in OGBench's simulators; allowed with "
                        f"task.source={task_source(cfg['task'])}: false")
    if cfg["eval"]["video"] and importlib.util.find_spec("PIL") is None:
        problems.append("eval.video=True: needs Pillow (pip install pillow), which is not installed")
    subdirs = ["checkpoints", "scaling"] + (["logs"] if backend else []) + (["videos"] if cfg["eval"]["video"] else [])
    fast = cfg["compile"]
    if fast.get("fused", False) is False and (fast.get("precision", "fp32") not in ("fp32", "auto") or fast.get("cudagraph", False)):
        problems.append("compile.precision=bf16 and compile.cudagraph=true: allowed only with compile.fused=true or auto")
    if fast.get("cudagraph", False) and not str(cfg["device"]).startswith("cuda"):
        problems.append(f"compile.cudagraph=true: allowed only on a CUDA device, device={cfg['device']!r}")
    problems += _output_problems("output_dir", Path(cfg["output_dir"]), subdirs)
    problems += _task_problems(cfg["task"])
    problems += demo_problems(cfg)
    _raise(problems, "training")


def demo_problems(cfg: Mapping[str, Any], conf_dir: Path | None = None) -> list[str]:
    """A named demo (``cfg.demo_name``, set by ``+demo=<name>``) run with one of the settings it fixes changed: it
    would run another setting under the demo's name and output folder, so each changed key is named.

    >>> demo_problems({"demo_name": None})
    []
    """
    name = cfg.get("demo_name")
    if name is None:
        return []
    path = (conf_dir or CONF_DIR) / "demo" / f"{name}.yaml"
    if not path.is_file():
        return [f"demo_name={name!r}: no such demo in {path.parent}"]
    fixed = flatten({k: v for k, v in OmegaConf.to_container(OmegaConf.load(path)).items() if k not in ("hydra", "demo_name")})
    found = flatten(cfg)
    return [f"{key}={found.get(key)!r}: +demo={name} fixes it at {value!r} (its table is of that setting); drop "
            f"the override, or run your own setting in its own output_dir (without +demo={name}, or with demo_name=null)"
            for key, value in fixed.items() if found.get(key) != value]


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
    checkpoint = Path(cfg["checkpoint"]).expanduser()
    if checkpoint.is_file() and cfg["device"] != "cpu":
        problems.append(f"device={cfg['device']!r}: an exported policy ({checkpoint.name}) runs on the CPU; allowed: 'cpu'")
    elif not checkpoint.exists():
        problems.append(f"checkpoint={cfg['checkpoint']!r}: allowed: an existing checkpoint (a checkpoint-<step> "
                        "directory), a run's checkpoints directory or an exported policy file")
    problems += _output_problems("output_dir", Path(cfg["output_dir"]), [])
    if (Path(cfg["output_dir"]) / "scaling.csv").is_file() and not cfg.get("overwrite", False):
        problems.append(f"output_dir={cfg['output_dir']!r}: it holds a scaling report (scaling.csv) already, which "
                        "this evaluation would replace; allowed: another folder, or overwrite=true")
    _raise(problems, "evaluation")


def validate_export_config(cfg: Mapping[str, Any]) -> None:
    """Raise :class:`ConfigError` listing every problem of a composed ``conf/export.yaml`` config.

    >>> validate_export_config({"checkpoint": "missing", "output": "policy.pt2"})
    Traceback (most recent call last):
    ...
    torchrl_sorl.trainer.config_schema.ConfigError: invalid export config (...
    """
    problems = _schema_problems(flatten(cfg), EXPORT)
    if is_adaptive(cfg.get("num_steps")):
        problems = [f"num_steps={cfg['num_steps']!r}: {ADAPTIVE_NOT_EXPORTED}" if p.startswith("num_steps=") else p
                    for p in problems]
    if problems:
        _raise(problems, "export")
    if (cfg.get("budget_ms") is None) != (cfg.get("report") is None):
        problems.append(f"budget_ms={cfg.get('budget_ms')!r}, report={cfg.get('report')!r}: allowed: both (the "
                        "budget picks a cell of the report) or neither")
    elif cfg.get("report") is not None and not Path(cfg["report"]).expanduser().is_file():
        problems.append(f"report={cfg['report']!r}: allowed: an existing scaling report CSV (scaling.csv)")
    if not Path(cfg["checkpoint"]).expanduser().is_dir():
        problems.append(f"checkpoint={cfg['checkpoint']!r}: allowed: an existing checkpoint (a checkpoint-<step> "
                        "directory) or a run's checkpoints directory")
    output = Path(cfg["output"]).expanduser()
    if output.is_dir():
        problems.append(f"output={cfg['output']!r}: a directory; allowed: a file name")
    elif cfg["format"] == "pt2" and output.suffix != ".pt2":
        problems.append(f"output={cfg['output']!r}: format=pt2 (an AOTInductor package) needs a name ending in .pt2")
    else:
        problems += [f"output={cfg['output']!r}: {p}" for p in [writable_dir_problem(output.parent)] if p]
    if cfg["threads"] is not None and cfg["format"] != "pt2":
        problems.append(f"threads={cfg['threads']!r}: allowed only with format=pt2 (null otherwise)")
    if cfg["format"] == "onnx":
        missing = [m for m in ("onnx", "onnxscript", "onnxruntime") if importlib.util.find_spec(m) is None]
        if missing:
            problems.append(f"format='onnx': needs {', '.join(missing)} (pip install 'torchrl-sorl[export]')")
    _raise(problems, "export")


#: The trainer's config tree, package data of ``torchrl_sorl`` (``torchrl_sorl/conf/``; the checkout's top-level
#: ``conf`` is a symlink to it), so that an installed wheel composes it too: the example scripts' ``config_path``,
#: the tests and :func:`register_configs` (its environments give ``task=`` options) all read this one path.
CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


def register_configs(conf_dir: Path = CONF_DIR) -> None:
    """Store the settings' defaults for ``conf/`` (group ``torchrl_sorl``) and one ``task=<OGBench task name>``
    option per task of each environment in ``conf_dir/ogbench`` (so that ``hydra.compose`` over ``conf/`` with
    ``task=...`` selects that environment's settings). Runs at import.

    >>> ConfigStore.instance().repo["torchrl_sorl"]["loss_sorl.yaml"].node.q_loss_coef
    100.0
    """
    cs = ConfigStore.instance()
    cs.store(group="torchrl_sorl", name="train", node=asdict(TrainSettings()))
    cs.store(group="torchrl_sorl", name="evaluate", node=asdict(EvaluateSettings()))
    cs.store(group="torchrl_sorl", name="export", node=asdict(ExportSettings()))
    cs.store(group="torchrl_sorl", name="loss_sorl", node={"name": "sorl", **asdict(SORLLossSettings())})
    fql_optim = {"optimizer_mode": default_of(FQLUpdater, "optimizer"), "lr": default_of(FQLUpdater, "lr"),
                 "grad_clip_norm": default_of(FQLUpdater, "grad_clip_norm")}
    cs.store(group="torchrl_sorl", name="loss_fql", node={  # FQL acts in one step: M = 1 only
        "loss": {"name": "fql", **asdict(FQLLossSettings())}, "optim": fql_optim,
        "eval": {"num_steps": [1], "sweep": {"num_steps": [1]}},
    })
    register_task_options(sorted(p.stem for p in (conf_dir / "ogbench").glob("*.yaml")))


register_configs()


@contextlib.contextmanager
def _store_groups_hidden(names: set[str]) -> Iterator[None]:
    """Hide Hydra ConfigStore groups named like plain config keys or like ``conf/``'s own groups while composing.

    Once ``torchrl_sorl.trainer.torchrl_configs`` is imported, TorchRL's groups (``checkpoint``, ``env``, ``loss``,
    ...) are in this process's ConfigStore: ``checkpoint=<path>`` (``conf/evaluate.yaml``'s key) would be read as
    a group choice, and ``conf/loss/sorl.yaml`` would be merged with the stored ``loss/sorl`` dataclass as its
    schema. The scripts over ``conf/`` never import those configs.
    """
    repo = ConfigStore.instance().repo
    hidden = {name: repo.pop(name) for name in names if name in repo}
    try:
        yield
    finally:
        repo.update(hidden)


@contextlib.contextmanager
def conf_initialized(overrides: Sequence[str] = ()) -> Iterator[None]:
    """Hydra initialised on ``conf/`` (``CONF_DIR``), with the ConfigStore groups that would clash hidden, for
    ``hydra.compose`` in a process that may also hold TorchRL's config groups."""
    plain_keys = {o.split("=", 1)[0] for o in overrides if "=" in o and "." not in o.split("=", 1)[0]}
    groups = {path.name for path in CONF_DIR.iterdir() if path.is_dir() and path.name != "hydra"}  # Hydra's own
    outer = GlobalHydra.instance()
    held = outer.hydra if outer.is_initialized() else None  # inside another Hydra context (the native door's)
    outer.clear()
    try:
        with _store_groups_hidden(plain_keys | groups), initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            yield
    finally:
        if held is not None:
            GlobalHydra.instance().clear()
            GlobalHydra.instance().initialize(held)


def compose_train_config(overrides: Sequence[str] = (), config_name: str = "config") -> dict[str, Any]:
    """``conf/`` composed with ``overrides`` (``task=<OGBench task>`` expanded as ``examples/sorl/train.py`` does),
    resolved, as plain containers: what the script passes to its run (``output_dir``, which defaults to Hydra's run
    directory, must be given).

    >>> compose_train_config(["task=cube-single-play-singletask-task2", "output_dir=out"])["task"]["name"]
    'cube-single-play-singletask-task2-v0'
    """
    overrides = expand_task_overrides(list(overrides))
    with conf_initialized(overrides):
        return OmegaConf.to_container(compose(config_name=config_name, overrides=overrides), resolve=True)

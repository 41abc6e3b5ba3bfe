"""The methods the trainer trains, each one object: SORL (``loss=sorl``) and FQL (``loss=fql``, TorchRL's ``FQLLoss``).

A :class:`Method` says how to build its loss from the ``network`` / ``loss`` configs, its updater, its acting
policy at (M, N), its loss terms for validation, the settings a report copies, and what it cannot do (step counts,
ranking rules, fast paths, export). Everything that differs between methods is here; everything else (the
training loop, evaluation, the config checks, export) asks the loss's method (:func:`method_of`) or the config's
(:func:`method_named`) instead of testing types or names. A third method is a third :class:`Method` in
``METHODS`` (plus its settings dataclass in ``trainer/config_schema.py`` and its ``conf/loss/<name>.yaml``).

SORL: Espinosa-Dice et al., arXiv 2505.22866. FQL: Park, Li and Levine, arXiv 2502.02538.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import TensorSpec
from torchrl.objectives import FQLLoss
from torchrl.objectives.common import LossModule

from torchrl_sorl.baselines import FQLUpdater, fql_loss_terms, fql_policy, make_fql_loss
from torchrl_sorl.compiling import say_once, use_compile_cache
from torchrl_sorl.envs import acts_in_unit_box
from torchrl_sorl.modules import (
    AdaptiveActor,
    BestOfNActor,
    FastPolicy,
    ShortcutActor,
    ShortcutNet,
    make_sorl_critic,
)
from torchrl_sorl.modules.adaptive import AdaptiveSteps, is_adaptive, step_entry
from torchrl_sorl.objectives import SORLLoss
from torchrl_sorl.update import SORLUpdater, Updater

__all__ = ["FQL", "METHODS", "SORL", "Method", "method_name", "method_named", "method_of"]

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Method:
    """One trainable method: how to build and use its loss, and what it cannot do.

    Attributes:
        name: its ``loss.name``.
        loss_type: the loss class it trains (:func:`method_of` finds a loss's method by it).
        build_loss: ``(obs_dim, action_spec, network_cfg, loss_cfg) -> loss``.
        make_updater: ``(loss, optim_cfg, compile_cfg) -> updater`` (:class:`~torchrl_sorl.update.Updater`).
        policy: ``(loss, num_steps, num_samples, verifier) -> policy`` acting at (M, N); ``num_steps`` may be an
            adaptive rule (``"adaptive:<rule>:<tol>"``, :mod:`torchrl_sorl.modules.adaptive`) where the method has
            a step ladder (SORL; ``step_counts`` refuses it otherwise).
        loss_terms: ``(loss, batch) -> {name: term}``: every loss term and diagnostic without an update.
        settings: ``loss -> {name: value}``: the loss's main coefficients, copied into every report row.
        training_steps: ``loss -> context manager`` after which the actor acts as trained (acting may change it).
        step_counts: the M it acts at (``None``: any), and ``acts``, why when limited.
        verifiers: the best-of-N ranking rules it has (``None``: any).
        fast_paths: whether its update has the compiled / fused / bf16 / CUDA-graph paths.
        exportable: whether :mod:`torchrl_sorl.export` writes its policy.

    Examples:
        >>> method_named("fql").step_counts, SORL.step_counts
        ((1,), None)
    """

    name: str
    loss_type: type[LossModule]
    build_loss: Callable[[int, TensorSpec, Mapping[str, Any], Mapping[str, Any]], LossModule]
    make_updater: Callable[[LossModule, Mapping[str, Any], Mapping[str, Any]], Updater]
    policy: Callable[[LossModule, int, int, str], TensorDictModuleBase]
    loss_terms: Callable[[LossModule, TensorDictBase], dict[str, torch.Tensor]]
    settings: Callable[[LossModule], dict[str, Any]]
    training_steps: Callable[[LossModule], contextlib.AbstractContextManager] = lambda loss: contextlib.nullcontext()
    step_counts: tuple[int, ...] | None = None
    acts: str = ""
    verifiers: tuple[str, ...] | None = None
    fast_paths: bool = True
    exportable: bool = True

    def step_problem(self, key: str, value: Any) -> str | None:
        """Why ``value`` (an M or a list of them, under ``key``) is not a step count this method acts at, or ``None``.

        >>> FQL.step_problem("eval.num_steps", [1, 2])
        'eval.num_steps=[1, 2]: loss=fql acts with its one-step policy, so M has no meaning; allowed: [1]'
        """
        values = value if isinstance(value, (list, tuple)) else [value]
        if self.step_counts is None or all(v in self.step_counts for v in values):
            return None
        adaptive = [v for v in values if is_adaptive(v)]
        if adaptive:
            return (f"{key}={value!r}: {', '.join(map(repr, adaptive))} choose M per state on a shortcut model's "
                    f"step ladder, and loss={self.name} {self.acts}; allowed: {list(self.step_counts)}")
        return f"{key}={value!r}: loss={self.name} {self.acts}; allowed: {list(self.step_counts)}"

    def sweep_problems(self, sweep: Mapping[str, Any], prefix: str) -> list[str]:
        """What an M x N sweep (its keys under ``prefix``) asks of this method that it cannot do.

        >>> FQL.sweep_problems({"num_steps": [1], "verifier": "lcb:1"}, "sweep.")
        ["sweep.verifier='lcb:1': loss=fql's best-of-N ranks by its critic's argmax; allowed: 'argmax'"]
        """
        problems = [p for p in [self.step_problem(f"{prefix}num_steps", sweep["num_steps"])] if p]
        adaptive = [v for v in sweep["num_steps"] if is_adaptive(v)] if isinstance(sweep["num_steps"], list) else []
        if adaptive and 1 not in sweep.get("num_samples", [1]) and not problems:
            problems.append(f"{prefix}num_steps={sweep['num_steps']!r}: adaptive entries act at N = 1 only, and "
                            f"{prefix}num_samples={sweep['num_samples']!r} lacks 1; allowed: add 1 to num_samples")
        if self.verifiers is not None and sweep["verifier"] not in self.verifiers:
            allowed = " / ".join(repr(v) for v in self.verifiers)
            problems.append(f"{prefix}verifier={sweep['verifier']!r}: loss={self.name}'s best-of-N ranks by its "
                            f"critic's argmax; allowed: {allowed}")
        return problems

    def update_problems(self, compile_cfg: Mapping[str, Any]) -> list[str]:
        """The ``compile.*`` settings this method's update does not have (none for a method with fast paths).

        >>> FQL.update_problems({"enabled": True, "precision": "fp32"})
        ['compile.enabled=True: not available with loss=fql (allowed: false / fp32)']
        """
        if self.fast_paths:
            return []
        fast = {f"compile.{k}": v for k, v in compile_cfg.items() if k in ("enabled", "fused", "cudagraph") and v is True}
        if compile_cfg.get("precision", "fp32") not in ("fp32", "auto"):
            fast["compile.precision"] = compile_cfg["precision"]
        return [f"{key}={value!r}: not available with loss={self.name} (allowed: false / fp32)" for key, value in fast.items()]


def _sorl_loss(obs_dim: int, action_spec: TensorSpec, network: Mapping[str, Any], loss: Mapping[str, Any]) -> SORLLoss:
    """``SORLLoss`` with the shortcut actor and critic ensemble described by the ``network``/``loss`` configs.

    ``loss`` holds ``SORLLoss``'s keyword arguments by their own names (``SORLLossSettings``), plus ``discount``
    (its TD(0) estimator's ``gamma``) and ``name``; other keys it lacks take ``SORLLoss``'s defaults. The actor
    acts at ``max_k_backprop`` steps until told otherwise.

    Examples:
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-1, 1, shape=(2,))
        >>> net = {"actor_hidden": [8], "critic_hidden": [8], "actor_layer_norm": False, "critic_layer_norm": True}
        >>> SORL.build_loss(3, spec, net, {"discount": 0.99, "max_k_backprop": 4, "num_qvalue_nets": 2}).k_values
        [1, 2, 4]
    """
    settings = {key: value for key, value in loss.items() if key not in ("name", "discount")}
    action_dim = action_spec.shape[-1]
    actor = ShortcutActor(
        ShortcutNet(obs_dim, action_dim, hidden_sizes=tuple(network["actor_hidden"]),
                    layer_norm=network["actor_layer_norm"]),
        spec=action_spec,
        num_steps=int(loss["max_k_backprop"]),
    )
    critics = make_sorl_critic(
        obs_dim, action_dim, num_qvalue_nets=int(loss["num_qvalue_nets"]),
        hidden_sizes=tuple(network["critic_hidden"]), layer_norm=network["critic_layer_norm"],
    )
    return SORLLoss(actor, critics, **settings).make_value_estimator(gamma=float(loss["discount"]))


def _fql_loss(obs_dim: int, action_spec: TensorSpec, network: Mapping[str, Any], loss: Mapping[str, Any]) -> FQLLoss:
    """TorchRL's ``FQLLoss`` with the reference's networks sized by ``network`` (:func:`~torchrl_sorl.baselines.
    make_fql_loss`; ``loss`` holds its keyword arguments). Refuses an action spec beyond [-1, 1]: FQL's networks
    and its one-step policy act in [-1, 1] (no mapping of the spec's bounds, unlike SORL's actor).

    Examples:
        >>> from torchrl.data import Bounded
        >>> net = {"actor_hidden": [8], "critic_hidden": [8], "actor_layer_norm": False, "critic_layer_norm": True}
        >>> FQL.build_loss(3, Bounded(-1, 1, shape=(2,)), net, {"name": "fql", "alpha": 10.0}).alpha
        10.0
    """
    space = getattr(action_spec, "space", None)
    if space is not None and not acts_in_unit_box(action_spec):
        raise ValueError(f"loss=fql acts in [-1, 1] (TorchRL's FQLLoss and its one-step policy clip there), but the "
                         f"env's action bounds are {space.low.tolist()} .. {space.high.tolist()}: its actions would "
                         "silently cover the wrong range. Use loss=sorl (its actor maps the env's bounds), or an env "
                         "and data in [-1, 1].")
    return make_fql_loss(
        obs_dim, action_spec.shape[-1], actor_hidden=tuple(network["actor_hidden"]),
        critic_hidden=tuple(network["critic_hidden"]), actor_layer_norm=network["actor_layer_norm"],
        critic_layer_norm=network["critic_layer_norm"], **{k: v for k, v in loss.items() if k != "name"},
    )


def _optim_options(optim: Mapping[str, Any]) -> dict[str, Any]:
    return {"lr": float(optim["lr"]), "grad_clip_norm": optim["grad_clip_norm"], "tau": float(optim["tau"]),
            "optimizer": optim["optimizer_mode"]}


def _sorl_updater(loss: SORLLoss, optim: Mapping[str, Any], compile_cfg: Mapping[str, Any]) -> SORLUpdater:
    enabled = compile_cfg["enabled"]
    if enabled is not False and compile_cfg.get("cache_dir"):
        use_compile_cache(compile_cfg["cache_dir"])
    return SORLUpdater(
        loss, **_optim_options(optim), compile=enabled, fused=compile_cfg.get("fused", False),
        precision=compile_cfg.get("precision", "fp32"), cudagraph=bool(compile_cfg.get("cudagraph", False)),
        planned_updates=int(optim["gradient_steps"]) if enabled == "auto" else None,
    )


def _fql_updater(loss: FQLLoss, optim: Mapping[str, Any], compile_cfg: Mapping[str, Any]) -> FQLUpdater:
    return FQLUpdater(loss, **_optim_options(optim))


def _sorl_policy(loss: SORLLoss, num_steps: int | str | AdaptiveSteps, num_samples: int,
                 verifier: str) -> TensorDictModuleBase:
    """The shortcut actor at M steps, best-of-N when N > 1 (ranked by ``verifier``), through
    :class:`~torchrl_sorl.modules.FastPolicy` where the networks have a plain-tensor form (else the modules, said
    once in the log). Sets the loss's ``ShortcutActor``'s ``num_steps`` (``loss.shortcut_actor``: the actor itself,
    or the one behind an encoder; ``Method.training_steps`` restores it). An adaptive
    ``num_steps`` (``"adaptive:<rule>:<tol>"``) gives :class:`~torchrl_sorl.modules.AdaptiveActor` up to the loss's
    ``max_k_backprop``, at N = 1 only."""
    entry = step_entry(num_steps)
    if isinstance(entry, AdaptiveSteps):
        if num_samples != 1:
            raise ValueError(f"num_steps={entry.name!r} acts at N = 1 only (it picks M per state), got num_samples="
                             f"{num_samples}; use a fixed M for best-of-N.")
        return AdaptiveActor.from_loss(loss, entry)
    loss.shortcut_actor.num_steps = num_steps  # not the encoder's TensorDictSequential, which would ignore it
    policy = (loss.actor_network if num_samples == 1
              else BestOfNActor.from_loss(loss, num_samples=num_samples, num_steps=num_steps, verifier=verifier))
    try:
        return FastPolicy(policy, compile=False)
    except (TypeError, ValueError) as error:
        say_once(_log, ("acting through the modules", id(loss)),
                 "acting through the TorchRL modules: no plain-tensor form (%s)", error)
        return policy


def _fql_policy(loss: FQLLoss, num_steps: int, num_samples: int, verifier: str) -> TensorDictModuleBase:
    """FQL's one-step policy (best-of-N over its critic); ``num_steps`` must be 1 and ``verifier`` argmax."""
    problems = FQL.sweep_problems({"num_steps": num_steps, "verifier": verifier}, "")
    if problems:
        raise ValueError("; ".join(problems))
    return fql_policy(loss, num_samples)


def _sorl_terms(loss: SORLLoss, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    critic_loss, critic_info = loss.qvalue_loss(batch)
    actor_loss, actor_info = loss.actor_loss(batch)
    critic_info.pop("td_error")
    terms = {"critic/loss": critic_loss, "actor/loss": actor_loss}
    terms.update({f"critic/{k}": v for k, v in critic_info.items()})
    terms.update({f"actor/{k}": v for k, v in actor_info.items()})
    return terms


SORL = Method(
    name="sorl", loss_type=SORLLoss, build_loss=_sorl_loss, make_updater=_sorl_updater, policy=_sorl_policy,
    loss_terms=_sorl_terms,
    settings=lambda loss: {"max_k_backprop": int(loss.max_k_backprop), "q_loss_coef": float(loss.q_loss_coef)},
    training_steps=lambda loss: loss.shortcut_actor.steps(loss.shortcut_actor.num_steps),
)
FQL = Method(
    name="fql", loss_type=FQLLoss, build_loss=_fql_loss, make_updater=_fql_updater, policy=_fql_policy,
    loss_terms=fql_loss_terms, settings=lambda loss: {"alpha": float(loss.alpha)},
    step_counts=(1,), acts="acts with its one-step policy, so M has no meaning", verifiers=("argmax",),
    fast_paths=False, exportable=False,
)
#: Every method by its ``loss.name``.
METHODS: dict[str, Method] = {method.name: method for method in (SORL, FQL)}


def method_named(name: str) -> Method:
    """The method called ``name`` (``loss.name``), or ``ValueError`` naming the known ones.

    >>> method_named("sorl") is SORL
    True
    """
    if name not in METHODS:
        raise ValueError(f"unknown method loss.name={name!r}; known: {sorted(METHODS)}")
    return METHODS[name]


def method_of(loss: LossModule) -> Method:
    """The method that trains ``loss`` (by its class), or ``TypeError`` naming the known loss classes.

    >>> method_of(make_fql_loss(3, 2, actor_hidden=(8,), critic_hidden=(8,))).name
    'fql'
    """
    for method in METHODS.values():
        if isinstance(loss, method.loss_type):
            return method
    known = ", ".join(m.loss_type.__name__ for m in METHODS.values())
    raise TypeError(f"no method trains a {type(loss).__name__}; known losses: {known}")


def method_name(loss_cfg: Mapping[str, Any]) -> str:
    """``loss.name``; ``"sorl"`` for configs saved before the key existed.

    >>> method_name({"name": "fql"}), method_name({"q_loss_coef": 100.0})
    ('fql', 'sorl')
    """
    return loss_cfg.get("name", "sorl")

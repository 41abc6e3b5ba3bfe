"""What the trainer trains, by ``loss.name``: SORL (``loss=sorl``) or FQL (``loss=fql``, TorchRL's ``FQLLoss``).

Everything the loop does that depends on the method goes through here: building the loss and its updater, the
acting policy for M steps and best-of-N, the loss terms that validation logs, and the sweep report's columns.
FQL acts with its one-step policy, so M has no meaning for it: only M = 1 is accepted (the config schema refuses
other step counts before a run starts) and best-of-N scores the one-step policy's candidates with FQL's critic.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import TensorSpec
from torchrl.objectives import FQLLoss
from torchrl.objectives.common import LossModule

from torchrl_sorl.baselines import FQLUpdater, fql_loss_terms, fql_policy, make_fql_loss
from torchrl_sorl.modules import BestOfNActor
from torchrl_sorl.objectives import SORLLoss
from torchrl_sorl.trainer.builders import build_loss
from torchrl_sorl.trainer.update import SORLUpdater

__all__ = ["METHODS", "acting_policy", "build_method_loss", "build_updater", "loss_terms", "make_policy",
           "method_name", "policy_maker", "sweep_extra"]

METHODS = ("sorl", "fql")


def method_name(loss_cfg: Mapping[str, Any]) -> str:
    """``loss.name``; ``"sorl"`` for configs saved before the key existed.

    >>> method_name({"name": "fql"}), method_name({"q_loss_coef": 100.0})
    ('fql', 'sorl')
    """
    return loss_cfg.get("name", "sorl")


def build_method_loss(obs_dim: int, action_spec: TensorSpec, network: Mapping[str, Any],
                      loss_cfg: Mapping[str, Any]) -> LossModule:
    """The loss module that ``loss.name`` names, its networks sized by ``network``.

    Examples:
        >>> from torchrl.data import Bounded
        >>> net = {"actor_hidden": [8], "critic_hidden": [8], "actor_layer_norm": False, "critic_layer_norm": True}
        >>> cfg = {"name": "fql", "num_qvalue_nets": 2, "discount": 0.99, "q_agg": "mean", "alpha": 10.0,
        ...        "flow_steps": 10, "normalize_q_loss": False}
        >>> type(build_method_loss(3, Bounded(-1, 1, shape=(2,)), net, cfg)).__name__
        'FQLLoss'
    """
    if method_name(loss_cfg) == "sorl":
        return build_loss(obs_dim, action_spec, network, loss_cfg)
    return make_fql_loss(
        obs_dim, action_spec.shape[-1], actor_hidden=tuple(network["actor_hidden"]),
        critic_hidden=tuple(network["critic_hidden"]), actor_layer_norm=network["actor_layer_norm"],
        critic_layer_norm=network["critic_layer_norm"], num_qvalue_nets=int(loss_cfg["num_qvalue_nets"]),
        flow_steps=int(loss_cfg["flow_steps"]), alpha=float(loss_cfg["alpha"]), q_agg=loss_cfg["q_agg"],
        normalize_q_loss=bool(loss_cfg["normalize_q_loss"]), discount=float(loss_cfg["discount"]),
    )


def build_updater(loss: LossModule, optim: Mapping[str, Any], compile_cfg: Mapping[str, Any]) -> SORLUpdater | FQLUpdater:
    """The loss's updater from the ``optim`` and ``compile`` configs (the fast paths exist for SORL only)."""
    if isinstance(loss, FQLLoss):
        return FQLUpdater(loss, lr=float(optim["lr"]), grad_clip_norm=optim["grad_clip_norm"],
                          tau=float(optim["tau"]), optimizer=optim["optimizer"])
    return SORLUpdater(
        loss, lr=float(optim["lr"]), grad_clip_norm=optim["grad_clip_norm"], tau=float(optim["tau"]),
        optimizer=optim["optimizer"], compile=bool(compile_cfg["enabled"]),
        fused=bool(compile_cfg.get("fused", False)), precision=compile_cfg.get("precision", "fp32"),
        cudagraph=bool(compile_cfg.get("cudagraph", False)),
    )


def make_policy(loss: LossModule, num_steps: int, num_samples: int) -> TensorDictModuleBase:
    """The trained policy at ``num_steps`` Euler steps, best-of-``num_samples`` when N > 1.

    SORL: this sets ``loss.actor_network.num_steps`` (:func:`policy_maker` restores it). FQL: its one-step
    policy; ``num_steps`` must be 1.

    Examples:
        >>> # policy = make_policy(loss, num_steps=8, num_samples=16)
    """
    if isinstance(loss, FQLLoss):
        if num_steps != 1:
            raise ValueError(f"FQL acts with its one-step policy: num_steps must be 1, got {num_steps}.")
        return fql_policy(loss, num_samples)
    actor = loss.actor_network
    actor.num_steps = num_steps
    if num_samples == 1:
        return actor
    return BestOfNActor.from_loss(loss, num_samples=num_samples, num_steps=num_steps)


@contextlib.contextmanager
def policy_maker(loss: LossModule) -> Iterator[Callable[[int, int], TensorDictModuleBase]]:
    """``make_policy`` bound to ``loss`` for a ``with`` block; a SORL actor's training step count is restored."""
    steps = loss.actor_network.steps(loss.actor_network.num_steps) if isinstance(loss, SORLLoss) else None
    with steps or contextlib.nullcontext():
        yield lambda num_steps, num_samples: make_policy(loss, num_steps, num_samples)


@contextlib.contextmanager
def acting_policy(loss: LossModule, num_steps: int, num_samples: int) -> Iterator[TensorDictModuleBase]:
    """:func:`make_policy` for the duration of a ``with`` block."""
    with policy_maker(loss) as make:
        yield make(num_steps, num_samples)


def loss_terms(loss: LossModule, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """Every loss term and diagnostic on ``batch`` without an update, named as the updater's metrics."""
    if isinstance(loss, FQLLoss):
        return fql_loss_terms(loss, batch)
    critic_loss, critic_info = loss.qvalue_loss(batch)
    actor_loss, actor_info = loss.actor_loss(batch)
    critic_info.pop("td_error")
    terms = {"critic/loss": critic_loss, "actor/loss": actor_loss}
    terms.update({f"critic/{k}": v for k, v in critic_info.items()})
    terms.update({f"actor/{k}": v for k, v in actor_info.items()})
    return terms


def sweep_extra(loss_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The settings copied into every row of the scaling sweep: the method's main coefficients.

    >>> sweep_extra({"name": "fql", "alpha": 10.0})
    {'alpha': 10.0}
    """
    if method_name(loss_cfg) == "fql":
        return {"alpha": float(loss_cfg["alpha"])}
    return {"max_k_backprop": int(loss_cfg["max_k_backprop"]),
            "q_loss_coef": float(loss_cfg["q_loss_coef"])}

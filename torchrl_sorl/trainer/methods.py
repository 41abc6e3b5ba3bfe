"""What the trainer trains, by ``loss.name``: SORL (``loss=sorl``) or FQL (``loss=fql``, TorchRL's ``FQLLoss``).

What the loop builds that depends on the method comes from here: the loss and its updater, the loss terms that
validation logs, and the sweep report's columns; the acting policy (M steps, best-of-N; FQL: its one-step policy,
M = 1 only) is :mod:`torchrl_sorl.acting`'s.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torchrl.data import TensorSpec
from torchrl.objectives import FQLLoss
from torchrl.objectives.common import LossModule

from torchrl_sorl.baselines import FQLUpdater, make_fql_loss
from torchrl_sorl.trainer.builders import build_loss
from torchrl_sorl.update import SORLUpdater

__all__ = ["build_method_loss", "build_updater", "method_name", "method_of", "sweep_extra"]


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
        >>> type(build_method_loss(3, Bounded(-1, 1, shape=(2,)), net, {"name": "fql", "alpha": 10.0})).__name__
        'FQLLoss'
    """
    if method_name(loss_cfg) == "sorl":
        return build_loss(obs_dim, action_spec, network, loss_cfg)
    return make_fql_loss(
        obs_dim, action_spec.shape[-1], actor_hidden=tuple(network["actor_hidden"]),
        critic_hidden=tuple(network["critic_hidden"]), actor_layer_norm=network["actor_layer_norm"],
        critic_layer_norm=network["critic_layer_norm"], **{k: v for k, v in loss_cfg.items() if k != "name"},
    )


def build_updater(loss: LossModule, optim: Mapping[str, Any], compile_cfg: Mapping[str, Any]) -> SORLUpdater | FQLUpdater:
    """The loss's updater from the ``optim`` and ``compile`` configs (the fast paths exist for SORL only)."""
    options = {"lr": float(optim["lr"]), "grad_clip_norm": optim["grad_clip_norm"], "tau": float(optim["tau"]),
               "optimizer": optim["optimizer_mode"]}
    if isinstance(loss, FQLLoss):
        return FQLUpdater(loss, **options)
    return SORLUpdater(
        loss, **options, compile=bool(compile_cfg["enabled"]),
        fused=compile_cfg.get("fused", False), precision=compile_cfg.get("precision", "fp32"),
        cudagraph=bool(compile_cfg.get("cudagraph", False)),
    )


def method_of(loss: LossModule) -> str:
    """``"fql"`` for TorchRL's ``FQLLoss``, else ``"sorl"``: the name a report gives the trained loss.

    >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
    >>> method_of(SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,))))
    'sorl'
    """
    return "fql" if isinstance(loss, FQLLoss) else "sorl"


def sweep_extra(loss: LossModule) -> dict[str, Any]:
    """The settings copied into every row of the scaling sweep: the trained loss's main coefficients.

    >>> from torchrl.data import Bounded
    >>> net = {"actor_hidden": [8], "critic_hidden": [8], "actor_layer_norm": False, "critic_layer_norm": True}
    >>> sweep_extra(build_method_loss(3, Bounded(-1, 1, shape=(2,)), net, {"name": "fql", "alpha": 10.0}))
    {'alpha': 10.0}
    """
    if isinstance(loss, FQLLoss):
        return {"alpha": float(loss.alpha)}
    return {"max_k_backprop": int(loss.max_k_backprop), "q_loss_coef": float(loss.q_loss_coef)}

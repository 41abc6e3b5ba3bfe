"""SORL's update as a TorchRL :class:`~torchrl.trainers.OptimizationStepper`.

Espinosa-Dice et al., arXiv 2505.22866: per batch a critic step, then an actor step, then both target updates,
performed by :class:`~torchrl_sorl.trainer.SORLUpdater` in either optimiser mode (``"separate"`` or the
authors' ``"reference"``).
"""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase
from torchrl.trainers.trainers import OptimizationStepper, Trainer

from torchrl_sorl.checkpoint import check_finite
from torchrl_sorl.update import SORLUpdater

__all__ = ["SORLOptimizationStepper"]


class SORLOptimizationStepper(OptimizationStepper):
    """One SORL update per sub-batch, through a :class:`~torchrl_sorl.trainer.SORLUpdater`.

    The updater owns the optimiser(s) and both target updates (the reference mode averages the targets
    towards the *pre-step* parameters, which a ``post_optim`` target hook cannot see), so a trainer using this
    stepper must not also step a target updater. Returns the updater's detached metrics (``critic/...``,
    ``actor/...``). With ``stop_on_nonfinite`` a non-finite loss raises
    :class:`~torchrl_sorl.checkpoint.NonFiniteLossError` naming the term and the update, before the trainer
    can save the broken state. Checkpoints hold the optimiser state (``state_dict``) under the trainer's
    ``optimization_stepper`` module.

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> from torchrl_sorl.trainer import SORLUpdater
        >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
        >>> stepper = SORLOptimizationStepper(SORLUpdater(loss, optimizer="reference"))
        >>> sorted(stepper.state_dict()["optimizers"])
        ['optimizer']
    """

    def __init__(self, updater: SORLUpdater, *, stop_on_nonfinite: bool = True) -> None:
        self.updater = updater
        self.stop_on_nonfinite = stop_on_nonfinite

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        """Critic step, actor step and target updates on ``sub_batch``; returns detached scalar metrics."""
        metrics = self.updater.step(sub_batch)
        if self.stop_on_nonfinite:
            losses = {k: v for k, v in metrics.items() if k.endswith("loss") or "/loss_" in k}
            check_finite(losses, step=trainer.completed_steps)
        return metrics

    def state_dict(self) -> dict[str, Any]:
        return {"optimizers": self.updater.state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.updater.load_state_dict(state_dict["optimizers"])

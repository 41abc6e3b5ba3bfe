"""SORL as a TorchRL trainer: ``SORLTrainer`` on TorchRL's offline-to-online trainer, its optimisation stepper
and hooks. ``import torchrl_sorl.trainer.torchrl_configs`` registers the Hydra configs (``loss=sorl trainer=sorl``).

Mirrors ``torchrl.trainers.algorithms``; our own Hydra loop (``examples/sorl/train.py``) is ``torchrl_sorl.trainer``.
Espinosa-Dice et al., arXiv 2505.22866.

Examples:
    >>> from torchrl_sorl.algorithms import SORLOptimizationStepper, SORLTrainer
"""

from __future__ import annotations

from torchrl_sorl.algorithms.hooks import (
    OnlineEpisodeLogger,
    SORLEvaluationHook,
    SORLValidationHook,
)
from torchrl_sorl.algorithms.sorl_trainer import SORLTrainer, online_replay_buffer
from torchrl_sorl.algorithms.stepper import SORLOptimizationStepper

__all__ = [
    "OnlineEpisodeLogger",
    "SORLEvaluationHook",
    "SORLOptimizationStepper",
    "SORLTrainer",
    "SORLValidationHook",
    "online_replay_buffer",
]

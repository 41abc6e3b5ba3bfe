"""Networks and actors: the shortcut model, its sampler policy, best-of-N and the reference critic."""

from __future__ import annotations

from torchrl_sorl.modules.actors import BestOfNActor, ShortcutActor, validate_num_steps
from torchrl_sorl.modules.adaptive import AdaptiveActor, AdaptiveSteps
from torchrl_sorl.modules.ensemble import ensemble_values
from torchrl_sorl.modules.fast import FastPolicy
from torchrl_sorl.modules.networks import MLP, ConcatCritic, ShortcutNet, make_sorl_critic
from torchrl_sorl.modules.verifier import Verifier

__all__ = [
    "AdaptiveActor",
    "AdaptiveSteps",
    "BestOfNActor",
    "ConcatCritic",
    "FastPolicy",
    "MLP",
    "ShortcutActor",
    "ShortcutNet",
    "Verifier",
    "ensemble_values",
    "make_sorl_critic",
    "validate_num_steps",
]

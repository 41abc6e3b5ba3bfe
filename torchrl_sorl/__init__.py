"""torchrl_sorl: SORL (Espinosa-Dice et al., 2025, arXiv 2505.22866) as TorchRL modules and losses.

Examples:
    >>> from torchrl_sorl import ShortcutActor, ShortcutNet, BestOfNActor, SORLLoss, make_sorl_critic
"""

from __future__ import annotations

from torchrl_sorl.modules import (
    BestOfNActor,
    ShortcutActor,
    ShortcutNet,
    Verifier,
    make_sorl_critic,
)
from torchrl_sorl.objectives import SORLLoss

__version__ = "0.1.0"

__all__ = ["BestOfNActor", "SORLLoss", "ShortcutActor", "ShortcutNet", "Verifier", "make_sorl_critic"]

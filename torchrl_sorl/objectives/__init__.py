"""Loss modules: SORL as a TorchRL ``LossModule``."""

from __future__ import annotations

from torchrl_sorl.objectives.sorl import SORLLoss

__all__ = ["SORLLoss"]

"""Training utilities: the reference SORL update step."""

from __future__ import annotations

from torchrl_sorl.update import SORLUpdater

__all__ = ["SORLUpdater"]

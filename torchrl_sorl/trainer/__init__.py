"""The Hydra jobs' library side (loop, evaluation, export, configs); ``SORLUpdater`` is re-exported from
:mod:`torchrl_sorl.update` for older imports."""

from __future__ import annotations

from torchrl_sorl.update import SORLUpdater

__all__ = ["SORLUpdater"]

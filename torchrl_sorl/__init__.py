"""torchrl_sorl: SORL (Espinosa-Dice et al., 2025, arXiv 2505.22866) as TorchRL modules and losses."""

from __future__ import annotations

__version__ = "0.1.0"

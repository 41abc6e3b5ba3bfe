"""Baselines trained and evaluated exactly as SORL is: FQL (TorchRL's ``FQLLoss``).

Examples:
    >>> from torchrl_sorl.baselines import FQLUpdater, fql_policy, make_fql_loss
"""

from __future__ import annotations

from torchrl_sorl.baselines.fql import (
    FQLBestOfN,
    FQLUpdater,
    fql_loss_terms,
    fql_policy,
    make_fql_actor,
    make_fql_critic,
    make_fql_flow,
    make_fql_loss,
)

__all__ = ["FQLBestOfN", "FQLUpdater", "fql_loss_terms", "fql_policy", "make_fql_actor", "make_fql_critic",
           "make_fql_flow", "make_fql_loss"]

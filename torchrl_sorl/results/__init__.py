"""A sweep's results: find its runs (:mod:`.runs`), aggregate them into the paper's table (:mod:`.report`) beside
the published numbers (:mod:`.published`). SORL: Espinosa-Dice et al., arXiv 2505.22866.

Examples:
    >>> from torchrl_sorl.results import find_runs, write_sweep_report
"""

from __future__ import annotations

from torchrl_sorl.results.published import PUBLISHED_SUCCESS, published_success
from torchrl_sorl.results.report import write_sweep_report
from torchrl_sorl.results.runs import Run, find_runs

__all__ = ["PUBLISHED_SUCCESS", "Run", "find_runs", "published_success", "write_sweep_report"]

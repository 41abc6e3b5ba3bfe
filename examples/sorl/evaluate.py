"""Evaluate a SORL checkpoint: the steps x best-of-N test-time scaling sweep, table and plots.

    python examples/sorl/evaluate.py checkpoint=outputs/<task>/seed0/checkpoints/checkpoint-000000020000   # or .../checkpoints: the newest
    python examples/sorl/evaluate.py checkpoint=... sweep.num_steps=[1,2,4,8,16,32] sweep.num_samples=[1,8]

Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig, OmegaConf

from torchrl_sorl.trainer.config_schema import CONF_DIR
from torchrl_sorl.trainer.evaluate import evaluate_checkpoint
from torchrl_sorl.trainer.loop import exit_on_user_error

log = logging.getLogger(__name__)


@hydra.main(config_path=str(CONF_DIR), config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    with exit_on_user_error():
        rows, report = evaluate_checkpoint(OmegaConf.to_container(cfg, resolve=True))
    print(report["markdown"].read_text())
    log.info("scaling report: %s", {k: str(v) for k, v in report.items()})


if __name__ == "__main__":
    main()

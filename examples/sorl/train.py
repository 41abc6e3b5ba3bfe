"""Train SORL (or FQL, ``loss=fql``) offline on an OGBench task, evaluate it, and write the test-time scaling report.

    python examples/sorl/train.py                                   # embedded default (CPU, ~15 min)
    python examples/sorl/train.py ogbench=cube-single-play task_id=2 seed=3
    python examples/sorl/train.py task=cube-single-play-singletask-task2 seed=3     # the same run
    python examples/sorl/train.py -m seed=0,1,2                     # multirun, local launcher
    python examples/sorl/train.py -m +sweep=paper hydra/launcher=slurm   # the paper's grid (docs/sweeps.md)
    python examples/sorl/train.py resume=true                       # continue from the last checkpoint
    python examples/sorl/train.py loss=fql                          # FQL (TorchRL's FQLLoss), the same way

Espinosa-Dice et al., "Scaling Offline RL via Efficient and Expressive Shortcut Models", arXiv 2505.22866.
"""

from __future__ import annotations

import logging
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from torchrl_sorl.trainer.config_schema import CONF_DIR
from torchrl_sorl.trainer.loop import exit_on_user_error, train
from torchrl_sorl.trainer.run_dir import refuse_shared_job_folders
from torchrl_sorl.trainer.task_override import expand_task_overrides

log = logging.getLogger(__name__)


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    sweep = OmegaConf.to_container(HydraConfig.get().sweep, resolve=False)
    with exit_on_user_error(reraise=HydraConfig.get().mode == RunMode.MULTIRUN):  # multirun: fail this job only
        refuse_shared_job_folders(f"{sweep['dir']}/{sweep['subdir']}", "hydra.sweep.subdir")
        summary = train(OmegaConf.to_container(cfg, resolve=True))
    log.info("final evaluation (N=%s): %s", cfg.eval.num_samples, summary["eval"])
    if "report" in summary:
        print(summary["report"]["markdown"].read_text())
        log.info("scaling report: %s", {k: str(v) for k, v in summary["report"].items()})


if __name__ == "__main__":
    try:  # task=<OGBench task name> -> ogbench=<environment> task_id=<N>, before Hydra parses the command line
        sys.argv[1:] = expand_task_overrides(sys.argv[1:])
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    main()

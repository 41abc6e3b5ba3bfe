"""Export a SORL checkpoint's policy at a fixed (M, N) as one file: AOTInductor package, torch.export program or ONNX.

    python examples/sorl/export.py checkpoint=outputs/<task>/seed0/checkpoints num_steps=8 output=policy.pt2
    python examples/sorl/export.py checkpoint=... num_steps=8 num_samples=32 format=onnx output=policy.onnx
    python examples/sorl/evaluate.py checkpoint=policy.pt2      # the file's own (M, N) cell of the success table
    python examples/sorl/export.py checkpoint=... budget_ms=2 report=outputs/<task>/seed0/scaling/scaling.csv \
        output=policy.pt2   # the report's best fixed cell whose latency_ms_per_call fits 2 ms (anytime inference)

An adaptive-steps policy (num_steps=adaptive:...) picks M per state and is refused: export a fixed M or best-of-N.

docs/export.md; Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import json

import hydra
from omegaconf import DictConfig, OmegaConf

from torchrl_sorl.trainer.config_schema import CONF_DIR
from torchrl_sorl.trainer.export import export_checkpoint
from torchrl_sorl.trainer.loop import exit_on_user_error


@hydra.main(config_path=str(CONF_DIR), config_name="export", version_base="1.3")
def main(cfg: DictConfig) -> None:
    with exit_on_user_error():
        path, metadata = export_checkpoint(OmegaConf.to_container(cfg, resolve=True))
    print(f"wrote {path}")
    print(json.dumps(metadata, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()

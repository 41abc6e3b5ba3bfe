# A checkpoint's policy at a fixed (M, N) as one file (examples/sorl/export.py). The keys, their defaults and checks
# are declared once in torchrl_sorl/trainer/config_schema.py (ExportSettings): checkpoint=<a checkpoint-<step>
# directory, or a run's checkpoints directory> and output=<file> are required. budget_ms=<ms> report=<scaling.csv>
# picks (M, N) instead of num_steps / num_samples: the report's best fixed cell within the latency budget.
defaults:
  - /torchrl_sorl/export@_here_
  - _self_

hydra:
  run:
    dir: outputs/export/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false

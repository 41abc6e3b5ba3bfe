# A checkpoint's policy at a fixed (M, N) as one file (examples/sorl/export.py). The keys, their defaults and checks
# are declared once in torchrl_sorl/trainer/config_schema.py (ExportSettings): checkpoint=<a checkpoint-<step>
# directory, or a run's checkpoints directory> and output=<file> are required.
defaults:
  - /torchrl_sorl/export@_here_
  - _self_

hydra:
  run:
    dir: outputs/export/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false

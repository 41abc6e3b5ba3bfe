# Test-time scaling sweep of a checkpoint (examples/sorl/evaluate.py). The keys, their defaults and checks are
# declared once in torchrl_sorl/trainer/config_schema.py (EvaluateSettings): checkpoint=<a checkpoint-<step> directory, or a run's checkpoints directory> is required.
defaults:
  - /torchrl_sorl/evaluate@_here_
  - _self_

hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false

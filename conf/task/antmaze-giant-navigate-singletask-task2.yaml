# @package _global_
# antmaze-giant-navigate-singletask-task2-v0 with the SORL reference hyperparameters (SORL.md, per-environment settings).
defaults:
  - override /network: reference

task:
  name: antmaze-giant-navigate-singletask-task2-v0
  dataset_dir: ${oc.env:OGBENCH_DATA_DIR,'~/.ogbench/data'}
  download: false
  generate:   # their data comes from trained SAC experts: download only (task.download=true)
    enabled: false

loss:
  discount: 0.995
  q_agg: min
  q_loss_coef: 500.0
  detach_next_action: false   # with optim.optimizer=reference: the authors' update exactly (docs/sorl.md)

optim:
  optimizer: reference

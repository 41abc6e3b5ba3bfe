# @package _global_
# Shared by the SORL paper's 8 environments (conf/ogbench/): OGBench's official dataset, the reference networks
# and the authors' update exactly (optim.optimizer=reference with the TD target's gradient into the actor).
defaults:
  - override /network: reference

task:
  dataset_dir: ${oc.env:OGBENCH_DATA_DIR,'~/.ogbench/data'}
  download: false
  generate:
    enabled: false   # ant and humanoid data come from trained experts: downloaded only (cube, scene: setup/oracle_data)

loss:
  detach_next_action: false   # with optim.optimizer=reference: the authors' update exactly (docs/sorl.md)

optim:
  optimizer: reference

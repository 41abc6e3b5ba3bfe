# @package _global_
# Shared by the SORL paper's 8 environments (conf/ogbench/): OGBench's official dataset, the reference networks
# and the authors' update exactly (optim.optimizer_mode=reference; for SORL with the TD target's gradient into the
# actor, conf/loss_env/sorl/).
defaults:
  - override /network: reference

task:
  dataset_dir: ${oc.env:OGBENCH_DATA_DIR,'~/.ogbench/data'}
  download: false
  generate:
    enabled: false   # ant and humanoid data come from trained experts: downloaded only (cube, scene: setup/oracle_data)

optim:
  optimizer_mode: reference   # SORL: with loss.detach_next_action=false (conf/loss_env/sorl/) the authors' update exactly
                         # (docs/sorl.md); FQL: the FQL authors' one Adam over all networks

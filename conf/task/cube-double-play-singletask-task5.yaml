# @package _global_
# cube-double-play-singletask-task5-v0 with the SORL reference hyperparameters (SORL.md, per-environment settings).
defaults:
  - override /network: reference

task:
  name: cube-double-play-singletask-task5-v0
  dataset_dir: ${oc.env:OGBENCH_DATA_DIR,'~/.ogbench/data'}
  download: false
  generate:   # task.generate.enabled=true makes the dataset locally with OGBench's oracles instead
    enabled: false
    num_episodes: null   # OGBench's default (1000 episodes of 1001 steps)
    max_episode_steps: null
    seed: 0
    num_workers: 2

loss:
  discount: 0.99
  q_agg: mean
  q_loss_coef: 50.0
  detach_next_action: false   # with optim.optimizer=reference: the authors' update exactly (docs/sorl.md)

optim:
  optimizer: reference

# @package _global_
# pointmaze-large-navigate-singletask-task2-v0: OGBench pointmaze (not in the SORL paper; reference defaults, discount 0.99, q_agg mean).
defaults:
  - override /network: reference

task:
  name: pointmaze-large-navigate-singletask-task2-v0
  dataset_dir: ${oc.env:TORCHRL_SORL_DATA_DIR,data_cache/generated}   # generated here, never mixed with downloads
  download: false
  generate:
    enabled: true
    num_episodes: null   # OGBench's default (1000 episodes)
    max_episode_steps: null
    seed: 0
    num_workers: 2

loss:
  discount: 0.99
  q_agg: mean
  q_loss_coef: 100.0

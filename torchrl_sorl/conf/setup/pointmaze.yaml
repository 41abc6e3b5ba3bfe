# @package _global_
# Shared by OGBench's 4 pointmaze environments (not in the SORL paper): data generated here with OGBench's
# oracle-subgoal procedure, the reference networks, the reference defaults (discount 0.99, q_agg mean; SORL's
# q_loss_coef 100, FQL's alpha 10: the losses' own defaults).
defaults:
  - override /network: reference

task:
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

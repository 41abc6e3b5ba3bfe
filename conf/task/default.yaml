# @package _global_
# The embedded default: OGBench pointmaze-medium, task 1, on a small dataset generated locally once
# (OGBench's own oracle-subgoal procedure, cached in data_cache/generated), CPU-sized networks and budget.
task:
  name: pointmaze-medium-navigate-singletask-task1-v0
  dataset_dir: ${oc.env:TORCHRL_SORL_DATA_DIR,data_cache/generated}
  download: false
  generate:
    enabled: true
    num_episodes: 300
    max_episode_steps: null   # OGBench's default (1001)
    num_workers: 2
    seed: 0

optim:
  lr: 3.0e-4
  gradient_steps: 20000

eval:
  interval: 5000
  num_episodes: 20
  sweep:
    num_steps: [1, 2, 4, 8, 16]
    num_samples: [1, 4, 16]
    num_episodes: 20

checkpoint:
  interval: 5000

logger:
  log_interval: 500

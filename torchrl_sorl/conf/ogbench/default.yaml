# @package _global_
# The embedded default, sized for a 2-core CPU: OGBench pointmaze-medium task 3 (the shortest of its five
# start/goal pairs) on 300 "navigate" episodes generated locally once with OGBench's oracle-subgoal procedure
# (cached under data_cache/generated), 3 x 128 networks, 15k updates. Deviations from the reference, for the
# small budget: lr 1e-3 (reference 1e-4) and target tau 0.02 (reference 0.005), which propagate values faster.
task_id: 3
task:
  name: pointmaze-medium-navigate-singletask-task${task_id}-v0
  dataset_dir: ${oc.env:TORCHRL_SORL_DATA_DIR,data_cache/generated}
  download: false
  generate:
    enabled: true
    num_episodes: 300
    max_episode_steps: null   # OGBench's default (1001)
    num_workers: 2
    seed: 0

optim:
  lr: 1.0e-3
  tau: 0.02
  gradient_steps: 15000

eval:
  interval: 5000
  num_episodes: 10
  sweep:                      # M = 1, 2, 4, 8, 16 as conf/config.yaml
    num_samples: [1, 8]
    num_episodes: 20

checkpoint:
  interval: 5000

logger:
  log_interval: 500
  validation_interval: 5000   # on the generated validation episodes (30, a tenth of the training episodes)

# @package _global_
# OGBench antmaze-large-navigate (SORL paper), tasks 1-5: task_id=<N> (OGBench's default task: 1). The reference's
# per-environment settings (SORL.md); the rest is shared with the other paper environments (conf/setup/paper.yaml).
defaults:
  - /setup/paper

task_id: 1
task:
  name: antmaze-large-navigate-singletask-task${task_id}-v0

loss:
  discount: 0.99
  q_agg: min

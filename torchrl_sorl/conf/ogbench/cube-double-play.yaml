# @package _global_
# OGBench cube-double-play (SORL paper), tasks 1-5: task_id=<N> (OGBench's default task: 2). The reference's
# per-environment settings (SORL.md); the rest is shared with the other paper environments (conf/setup/paper.yaml).
defaults:
  - /setup/paper
  - /setup/oracle_data

task_id: 2
task:
  name: cube-double-play-singletask-task${task_id}-v0

loss:
  discount: 0.99
  q_agg: mean

# @package _global_
# OGBench pointmaze-medium-navigate (not in the SORL paper), tasks 1-5: task_id=<N> (OGBench's default task: 1).
defaults:
  - /setup/pointmaze

task_id: 1
task:
  name: pointmaze-medium-navigate-singletask-task${task_id}-v0

# @package _global_
# Paper environments whose data OGBench's scripted oracles make (cube, scene): task.generate.enabled=true makes
# the dataset locally instead of reading the official file.
task:
  generate:
    num_episodes: null   # OGBench's default (1000 episodes of 1001 steps)
    max_episode_steps: null
    seed: 0
    num_workers: 2

# @package _global_
# The SORL paper's protocol (Espinosa-Dice et al., arXiv 2505.22866): its 8 OGBench environments x 5 tasks x
# 8 seeds, each environment's own settings (conf/ogbench/), 1M updates, the M x best-of-N grid at M = 1, 2, 4, 8.
#   python examples/sorl/train.py -m +sweep=paper hydra/launcher=slurm                    # all 320 jobs
#   python examples/sorl/train.py -m +sweep=paper ogbench=cube-single-play hydra/launcher=slurm   # one environment
#   python examples/sorl/aggregate.py sweeps/paper                                       # the table (docs/sweeps.md)
# A command-line value of ogbench, task_id or seed replaces the list below. Every job's directory is fixed by its
# task and seed, and resume=true continues the checkpoints there (a job that has none starts from scratch), so a
# requeued, pre-empted or relaunched job picks up where it stopped.
resume: true

eval:
  final: false   # the grid's N = 1 column evaluates the same M with the same seeds
  sweep:
    num_steps: [1, 2, 4, 8]
    num_samples: [1, 4, 16, 32]
    num_episodes: 50

compile:
  # one compile cache for the whole grid (hydra.sweep.dir, two levels above each job's <task>/seed<k>): a job's
  # next seed, its requeued attempt or another task of the same sizes warms from what the first job compiled
  cache_dir: ${output_dir}/../../compile_cache

checkpoint:
  interval: 25000   # a pre-empted job redoes at most this many updates
  keep_last: 2

hydra:
  sweep:
    dir: sweeps/paper
    subdir: ${task.name}/seed${seed}
  sweeper:
    params:
      ogbench: antmaze-large-navigate,antmaze-giant-navigate,humanoidmaze-medium-navigate,humanoidmaze-large-navigate,antsoccer-arena-navigate,cube-single-play,cube-double-play,scene-play
      task_id: 1,2,3,4,5
      seed: range(8)

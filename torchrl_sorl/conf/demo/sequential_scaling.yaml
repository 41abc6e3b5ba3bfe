# @package _global_
# Issue 20's confirmed setting (docs/results/sequential_scaling/): where success rises from M = 1 to M = 4 Euler
# steps (then falls) at 15k updates on a 2-core CPU. The embedded default's task (pointmaze-medium task 3, 300
# generated episodes) with the oracle's action noise at 0.1 (OGBench's pointmaze default is 0.5), 4 x 256
# networks, the authors' update exactly (optim.optimizer_mode=reference, loss.detach_next_action=false), 15k
# updates, then the full M x best-of-N grid on 50 episodes per cell. The rise is the one-step policy failing at
# this budget (it is gone by 40k updates, where M = 1, 2 and 4 all succeed). The same setting as
# examples/sorl/study.py's pointmaze_noise0.1_reference-4x256
# (tests/trainer/test_demo.py checks it).
# Run: python examples/sorl/train.py +demo=sequential_scaling (changing a setting below is refused by name)
demo_name: sequential_scaling

task:
  generate:
    noise: 0.1

network:
  actor_hidden: [256, 256, 256, 256]
  critic_hidden: [256, 256, 256, 256]

optim:
  optimizer_mode: reference
  gradient_steps: 15000

loss:
  detach_next_action: false

eval:
  interval: 0          # no evaluation during training: the grid after it is the demo's table
  final: false
  sweep:
    num_steps: [1, 2, 4, 8, 16]
    num_samples: [1, 4, 16]
    num_episodes: 50

hydra:
  run:
    dir: outputs/demo_sequential_scaling/seed${seed}

# Test-time scaling sweep of a checkpoint (examples/sorl/evaluate.py).
checkpoint: ???
seed: 0
device: cpu
output_dir: ${hydra:runtime.output_dir}
num_envs: 10
sweep:
  enabled: true
  num_steps: [1, 2, 4, 8, 16]
  num_samples: [1, 4, 16, 32]
  num_episodes: 50

hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false

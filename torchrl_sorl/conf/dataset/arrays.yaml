# @package _global_
# A file of plain transition arrays instead of an OGBench task: python examples/sorl/train.py dataset=arrays
# task.name=<file.npz> task.env=<gymnasium env id>. The .npz holds observations, actions, rewards,
# next_observations, terminated (and optionally truncated, episode): torchrl_sorl.data.load_arrays. The policy is
# evaluated in the registered gymnasium env task.env; success is its info["success"] where it has one.
task:
  source: arrays
  name: null          # required: the .npz
  env: null           # required: the gymnasium env id
  generate:
    enabled: false    # generation makes OGBench data only

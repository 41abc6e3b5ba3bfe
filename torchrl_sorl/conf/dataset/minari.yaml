# @package _global_
# A Minari dataset instead of an OGBench task: python examples/sorl/train.py dataset=minari task.name=<dataset id or
# directory> (an id is looked up under MINARI_DATASETS_PATH; task.download=true fetches it). The policy is evaluated
# in the environment the dataset recovers (its eval_env); success is the env's info["success"] where it has one
# (otherwise the report's returns judge it). The rest (network, lr, budget, evaluation) is the selected ogbench=
# environment's, the embedded default's unless given.
task:
  source: minari
  name: null          # required: the dataset
  generate:
    enabled: false    # generation makes OGBench data only

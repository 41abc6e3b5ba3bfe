# SORL through TorchRL's own trainer and config groups (examples/torchrl_native/train_sorl.py).
# The groups marked "torchrl" are TorchRL's; loss=sorl, trainer=sorl, model=sorl_*, replay_buffer=ogbench and
# env=ogbench are registered by `import torchrl_sorl.trainer.torchrl_configs`. The task's settings (network, loss,
# lr, tau, budget, evaluation, dataset) are not written here: train_sorl.py puts those of task=<OGBench task>
# (default: examples/sorl/train.py's embedded default) from the one config tree torchrl_sorl/conf/ before the
# command line (torchrl_sorl.trainer.native_config: each native key below is a name of one conf/ setting).
# Composed without them (a script of your own), the groups give the reference's defaults (4 x 512, lr 1e-4, ...).
# Online fine-tuning is off (trainer.total_frames=0). TorchRL's own groups (optimizer, logger, ...) keep TorchRL's names.
defaults:
  - loss@loss: sorl
  - model@loss.actor_network: sorl_actor
  - model@loss.qvalue_network: sorl_critic
  - replay_buffer@dataset: ogbench
  - replay_buffer@validation_dataset: ogbench         # the -val split, for validation losses
  - env@env: ogbench
  - trainer@trainer: sorl
  - optimizer@optimizer: adam                         # torchrl
  - logger@logger: csv                                # torchrl
  - collector@collector: sync                         # torchrl; used when trainer.total_frames > 0
  - checkpoint@checkpoint: base                       # torchrl.checkpoint
  - checkpoint_rotation@checkpoint_rotation: base     # torchrl.checkpoint
  - _self_

task_name: pointmaze-medium-navigate-singletask-task3-v0   # the OGBench task (task=<task> on the command line sets it, with its settings)
resume: null        # a checkpoint or the checkpoints directory of an earlier run: continue it exactly
overwrite: false     # true: delete the checkpoints an earlier run left in run_dir and start over
run_dir: outputs/torchrl_native/${task_name}/seed${trainer.seed}

dataset:                      # task.* of conf/ (generated once with OGBench's oracle, shared with examples/sorl/train.py)
  name: ${task_name}

validation_dataset:           # the same file settings as dataset (they locate a generated file), its -val split
  name: ${task_name}
  split: val                  # generated (a tenth as many episodes) with the training file; null if absent
  dataset_dir: ${dataset.dataset_dir}
  generate:                   # what locates the generated file (a structured group takes no whole-node interpolation)
    enabled: ${dataset.generate.enabled}
    num_episodes: ${dataset.generate.num_episodes}
    max_episode_steps: ${dataset.generate.max_episode_steps}
    seed: ${dataset.generate.seed}
    noise: ${dataset.generate.noise}
  batch_size: ${dataset.batch_size}

env:
  name: ${task_name}

optimizer:
  eps: 1.0e-8                 # the reference's Adam (TorchRL's AdamConfig defaults to 1e-4)

logger:
  exp_name: sorl
  log_dir: ${run_dir}/logs

collector:
  _partial_: true             # completed by the trainer with the policy and trainer.total_frames
  create_env_fn: ${env}
  frames_per_batch: 1         # one env step per update, as the reference's online phase

checkpoint_rotation:
  directory: ${run_dir}/checkpoints

trainer:
  loss_module: ${loss}
  replay_buffer: ${dataset}
  optimizer: ${optimizer}
  lr: ${optimizer.lr}         # one learning rate: the optimizer's (a different trainer.lr is refused)
  total_frames: 0             # > 0: online fine-tuning for that many env steps after the offline phase
  collector: ${collector}
  eval_env: ${env}
  validation_dataset: ${validation_dataset}
  logger: ${logger}
  checkpoint: ${checkpoint}
  checkpoint_rotation: ${checkpoint_rotation}
  progress_bar: true
  compile_cache_dir: ${run_dir}/compile_cache   # torch.compile's caches follow the run (when it compiles)

hydra:
  run:
    dir: ${run_dir}
  job:
    chdir: false

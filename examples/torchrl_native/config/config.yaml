# SORL through TorchRL's own trainer and config groups (examples/torchrl_native/train_sorl.py).
# The groups marked "torchrl" are TorchRL's; loss=sorl, trainer=sorl, model=sorl_*, replay_buffer=ogbench and
# env=ogbench are registered by `import torchrl_sorl.trainer.torchrl_configs`. The values below are the embedded
# default of examples/sorl/train.py (pointmaze-medium task 3, 300 generated episodes, 3 x 128 networks,
# lr 1e-3, tau 0.02, 15k updates); online fine-tuning is off (trainer.total_frames=0). SORL's settings have the
# names of examples/sorl/train.py (loss.discount, trainer.optimizer_mode, trainer.gradient_steps, ...), declared
# once in torchrl_sorl/trainer/config_schema.py; TorchRL's own groups (optimizer, logger, ...) keep TorchRL's.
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

task: pointmaze-medium-navigate-singletask-task3-v0
resume: null        # a checkpoint or the checkpoints directory of an earlier run: continue it exactly
overwrite: false     # true: delete the checkpoints an earlier run left in run_dir and start over
run_dir: outputs/torchrl_native/${task}/seed${trainer.seed}

dataset:
  name: ${task}
  dataset_dir: ${oc.env:TORCHRL_SORL_DATA_DIR,data_cache/generated}
  generate:                   # made once with OGBench's oracle, shared with examples/sorl/train.py (task.generate)
    enabled: true
    num_episodes: 300
    num_workers: 2
  batch_size: 256

validation_dataset:           # the same file settings as dataset (they locate a generated file), its -val split
  name: ${task}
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
  name: ${task}

loss:                         # SORLLossSettings: the same names and defaults as examples/sorl/train.py's loss
  actor_network:
    hidden_sizes: [128, 128, 128]
  qvalue_network:
    hidden_sizes: [128, 128, 128]

optimizer:
  lr: 1.0e-3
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
  keep_last: 3

trainer:
  loss_module: ${loss}
  replay_buffer: ${dataset}
  optimizer: ${optimizer}
  lr: ${optimizer.lr}         # one learning rate: the optimizer's (a different trainer.lr is refused)
  optimizer_mode: separate    # or reference: the authors' joint Adam (with loss.detach_next_action=false)
  tau: 0.02
  gradient_steps: 15000       # offline updates (optim.gradient_steps of examples/sorl/train.py)
  total_frames: 0             # > 0: online fine-tuning for that many env steps after the offline phase
  collector: ${collector}
  eval_env: ${env}
  eval_interval: 5000
  eval_num_episodes: 10
  validation_dataset: ${validation_dataset}
  validation_interval: 5000   # the reference: 25k (validation_log_interval)
  logger: ${logger}
  log_interval: 500
  checkpoint: ${checkpoint}
  checkpoint_rotation: ${checkpoint_rotation}
  save_trainer_interval: 5000
  seed: 0
  progress_bar: true

hydra:
  run:
    dir: ${run_dir}
  job:
    chdir: false

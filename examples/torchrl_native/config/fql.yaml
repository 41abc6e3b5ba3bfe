# FQL (TorchRL's FQLLoss and FQLTrainer, Park et al., arXiv 2502.02538) through TorchRL's own configs on the
# same data and evaluation as SORL: python examples/torchrl_native/train_sorl.py --config-name fql
# loss=fql and trainer=fql are TorchRL's (FQLLossConfig, FQLTrainerConfig); model=fql_*, replay_buffer=ogbench,
# env=ogbench and the evaluation hook come from `import torchrl_sorl.trainer.torchrl_configs`. The values below are the
# embedded default's budget (pointmaze-medium task 3, 300 generated episodes, 3 x 128 networks, lr 1e-3, tau 0.02,
# 15k updates) with FQL's own settings (alpha 10, 10 flow steps, no gradient clipping, one Adam over all networks).
# TorchRL's FQLTrainer averages the target critic towards the updated critic (the FQL reference: the pre-step one;
# examples/sorl/train.py loss=fql does as the reference).
defaults:
  - loss@loss: fql                                    # torchrl
  - model@loss.flow_policy: fql_flow
  - model@loss.actor_network: fql_actor
  - model@loss.qvalue_network: fql_critic
  - replay_buffer@dataset: ogbench
  - env@env: ogbench
  - trainer@trainer: fql                              # torchrl
  - optimizer@optimizer: adam                         # torchrl
  - target_net_updater@target_net_updater: soft       # torchrl
  - logger@logger: csv                                # torchrl
  - checkpoint@checkpoint: base                       # torchrl.checkpoint
  - checkpoint_rotation@checkpoint_rotation: base     # torchrl.checkpoint
  - _self_

task_name: pointmaze-medium-navigate-singletask-task3-v0
resume: null        # a checkpoint or the checkpoints directory of an earlier run: continue it exactly
overwrite: false     # true: delete the checkpoints an earlier run left in run_dir and start over
run_dir: outputs/torchrl_native/fql/${task_name}/seed${trainer.seed}
obs_dim: ${ogbench_dim:${task_name},observation}
action_dim: ${ogbench_dim:${task_name},action}
hidden_sizes: [128, 128, 128]

dataset:
  name: ${task_name}
  dataset_dir: ${oc.env:TORCHRL_SORL_DATA_DIR,data_cache/generated}
  generate:                   # made once with OGBench's oracle, shared with examples/sorl/train.py (task.generate)
    enabled: true
    num_episodes: 300
    num_workers: 2
  batch_size: 256

env:
  name: ${task_name}

loss:
  alpha: 10.0                 # the FQL authors' value for mazes
  gamma: 0.99
  flow_policy: {obs_dim: "${obs_dim}", action_dim: "${action_dim}", hidden_sizes: "${hidden_sizes}", seed: "${trainer.seed}"}
  actor_network: {obs_dim: "${obs_dim}", action_dim: "${action_dim}", hidden_sizes: "${hidden_sizes}", seed: "${trainer.seed}"}
  qvalue_network: {obs_dim: "${obs_dim}", action_dim: "${action_dim}", hidden_sizes: "${hidden_sizes}", seed: "${trainer.seed}"}

optimizer:
  lr: 1.0e-3
  eps: 1.0e-8                 # the reference's Adam (TorchRL's AdamConfig defaults to 1e-4)

target_net_updater:
  tau: 0.02

logger:
  exp_name: fql
  log_dir: ${run_dir}/logs

checkpoint_rotation:
  directory: ${run_dir}/checkpoints
  keep_last: 3

trainer:
  loss_module: ${loss}
  replay_buffer: ${dataset}
  optimizer: ${optimizer}
  target_net_updater: ${target_net_updater}
  offline_steps: 15000
  clip_grad_norm: false       # FQL does not clip
  logger: ${logger}
  log_interval: 500
  checkpoint: ${checkpoint}
  checkpoint_rotation: ${checkpoint_rotation}
  save_trainer_interval: 5000
  seed: 0
  progress_bar: true
  hooks:                      # evaluation in the simulator, as for SORL; FQL acts in one step (M = 1)
    - _target_: torchrl_sorl.algorithms.hooks.SORLEvaluationHook
      env: ${env}
      interval: 5000
      num_steps: [1]
      num_episodes: 10

hydra:
  run:
    dir: ${run_dir}
  job:
    chdir: false

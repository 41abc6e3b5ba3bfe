# SORL offline training (examples/sorl/train.py; loss=fql trains FQL). Reference defaults from SORL.md; the embedded default task
# (ogbench=default) is sized to learn on a 2-core CPU in about 15 minutes.
# Pick a task with ogbench=<environment> task_id=<N> (conf/ogbench/: the paper's 8 environments, 4 pointmazes;
# each sets its per-environment settings), or task=<environment>-singletask-task<N> (examples/sorl/train.py
# expands it to the same two overrides).
defaults:
  - _self_           # first, so that an environment config's values override these defaults
  - network: small   # before ogbench, so that an environment may override it (paper environments select reference)
  - loss: sorl       # SORL (conf/loss/sorl.yaml); loss=fql trains FQL instead (conf/loss/fql.yaml); before ogbench,
                     # so that an environment's settings (discount, q_agg, ...) override the loss's defaults
  - ogbench: default
  - optional loss_env@_global_: ${loss}/${ogbench}   # an environment's settings for one loss (conf/loss_env/)

seed: 0
device: cpu
resume: false      # true: continue from the latest checkpoint in output_dir (changed settings are logged)
overwrite: false   # true: delete the checkpoints of an earlier run in output_dir and start over
output_dir: ${hydra:runtime.output_dir}

optim:
  optimizer: separate    # separate: one Adam per network, each clipped on its own (measured at least as good here,
                         # docs/trainer.md); reference: one Adam over actor + critic stepped twice per batch, as the
                         # authors' code (docs/sorl.md)
  lr: 1.0e-4
  grad_clip_norm: 1.0
  tau: 0.005
  batch_size: 256
  gradient_steps: 1000000

replay_buffer:
  storage: memory   # memory | memmap | device

eval:
  interval: 100000   # 0 disables periodic evaluation
  final: true
  num_episodes: 50
  num_envs: 10
  num_steps: [1, 2, 4, 8]   # Euler steps M, each evaluated (logged as eval/M<m>/...); the video uses the last
  num_samples: 1     # best-of-N
  video: false       # true: one final episode as a GIF in <output_dir>/videos (MUJOCO_GL=egl when headless)
  video_max_steps: 300
  sweep:
    enabled: true
    num_steps: [1, 2, 4, 8, 16]
    num_samples: [1, 4, 16, 32]
    num_episodes: 50

checkpoint:
  interval: 50000
  keep_last: 3
  fingerprint_rows: null   # null hashes every transition

compile:
  enabled: false
  fused: false        # the fused update: same math, plain tensors, fused Adam (docs/fast_path.md)
  precision: fp32     # fp32 | bf16 (bf16 autocast with fp32 weights; needs fused)
  cudagraph: false    # capture the update in CUDA graphs (CUDA only; needs fused)

logger:
  backend: csv        # csv | tensorboard | wandb | mlflow | "" (none)
  project_name: torchrl_sorl
  exp_name: null
  log_interval: 1000
  validation_interval: 25000   # the loss terms on a batch of the -val split (validation/...), as the reference;
                               # 0 disables; skipped, with a log line, when the dataset has no -val file
  progress: true

hydra:
  run:
    dir: outputs/${task.name}/seed${seed}
  sweep:
    dir: multirun/${task.name}
    subdir: seed${seed}
  job:
    chdir: false

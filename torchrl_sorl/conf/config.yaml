# SORL offline training (examples/sorl/train.py; loss=fql trains FQL). Every key, its default, its check and a
# one-line doc are declared once in torchrl_sorl/trainer/config_schema.py (TrainSettings, SORLLossSettings,
# FQLLossSettings; the reference defaults of SORL.md, read from SORLLoss's and SORLUpdater's signatures); this
# tree holds only what a method or an environment changes. The embedded default task (ogbench=default) is sized
# to learn on a 2-core CPU in about 15 minutes.
# Pick a task with ogbench=<environment> task_id=<N> (conf/ogbench/: the paper's 8 environments, 4 pointmazes;
# each sets its per-environment settings), or task=<environment>-singletask-task<N> (the same two overrides, on
# the command line and through hydra.compose). Composing this tree needs `import torchrl_sorl.trainer.config_schema`
# first (examples/sorl/train.py does it), which stores the declared defaults in Hydra's ConfigStore.
defaults:
  - /torchrl_sorl/train@_here_   # every setting's declared default
  - _self_
  - network: small   # before ogbench, so that an environment may override it (paper environments select reference)
  - loss: sorl       # SORL; loss=fql trains FQL instead (conf/loss/fql.yaml); before ogbench, so that an
                     # environment's settings (discount, q_agg, ...) override the loss's defaults
  - ogbench: default
  - dataset: ogbench   # dataset=minari task.name=<Minari dataset id or directory>: a Minari dataset instead
  - optional loss_env@_global_: ${loss}/${ogbench}   # an environment's settings for one loss (conf/loss_env/)
  - task: null       # task=<OGBench task name>: the same as ogbench=<environment> task_id=<N> (hydra.compose too)

hydra:
  run:
    dir: outputs/${task.name}/seed${seed}
  sweep:
    dir: multirun/${task.name}
    subdir: seed${seed}
  job:
    chdir: false

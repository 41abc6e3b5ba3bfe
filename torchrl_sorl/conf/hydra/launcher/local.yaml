# Jobs side by side as local processes (hydra-joblib-launcher: pip install -e ".[sweep-local]").
#   python examples/sorl/train.py -m +sweep=paper ogbench=cube-single-play hydra/launcher=local hydra.launcher.n_jobs=4
# joblib gives each process cpu_count // n_jobs OpenMP threads.
defaults:
  - joblib

n_jobs: 2

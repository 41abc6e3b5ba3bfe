# One SLURM array task per job (hydra-submitit-launcher: pip install -e ".[slurm]"); set partition / account for
# your cluster on the command line, e.g. hydra.launcher.partition=gpu hydra.launcher.account=myproject, and
# hydra.launcher.gpus_per_node=1 with +sweep=paper_gpu.
# Pre-emption and time-outs: submitit catches SLURM's signal, requeues the job with the same overrides, and the
# trainer resumes from the job's latest checkpoint (+sweep=paper sets resume=true). docs/sweeps.md.
defaults:
  - submitit_slurm

timeout_min: 1440        # per submission; a job that needs longer is requeued up to max_num_timeout times
max_num_timeout: 10
signal_delay_s: 120
tasks_per_node: 1
cpus_per_task: 8
mem_gb: 32
array_parallelism: 64

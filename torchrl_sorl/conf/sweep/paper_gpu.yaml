# @package _global_
# The paper sweep (sweep/paper.yaml) on one CUDA GPU per job: the dataset in GPU memory, the fused update in bf16
# autocast captured in CUDA graphs (docs/fast_path.md). Not yet run on a GPU: the wall time per job is unmeasured.
#   python examples/sorl/train.py -m +sweep=paper_gpu hydra/launcher=slurm hydra.launcher.gpus_per_node=1
defaults:
  - paper

device: cuda
replay_buffer:
  storage: device
compile:
  enabled: false   # CUDA graphs over the eager update; compiled losses inside CUDA graphs have not been tried
  fused: true
  precision: bf16
  cudagraph: true

hydra:
  sweep:
    dir: sweeps/paper_gpu   # not sweeps/paper: a CPU job's checkpoints are not continued in bf16 on a GPU

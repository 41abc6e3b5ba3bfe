# Jobs as Ray tasks (hydra-ray-launcher: pip install -e ".[ray]", in an environment of its own: it pins
# cloudpickle<3), on a running Ray cluster (`ray start --head` on the head node, `ray start --address=<head>:6379`
# on the others) or, with address=null, a local one. With +sweep=paper_gpu: hydra.launcher.ray.remote.num_gpus=1.
defaults:
  - ray

ray:
  init:
    address: auto        # null: start a local Ray instance
  remote:
    num_cpus: 8
    num_gpus: 0

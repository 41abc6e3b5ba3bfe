# Jobs as Ray tasks (hydra-ray-launcher: pip install -e ".[ray]"), on a running Ray cluster (`ray start --head`
# on the head node, `ray start --address=...` on the others) or, with address=null, a local one.
defaults:
  - ray

ray:
  init:
    address: auto        # null: start a local Ray instance
  remote:
    num_gpus: 1
    num_cpus: 8

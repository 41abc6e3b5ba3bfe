#!/usr/bin/env bash
# Do these commits train the same? 300 updates of the embedded default (seed 3) at each commit, in the
# reference and the default optimiser mode, each in its own worktree; the final networks are compared with the
# first commit's, tensor by tensor (torch.equal). Used to name the code of runs that started on different commits.
#   bash scripts/same_training.sh 3ee9b1e 744c0e6 HEAD        # logs and runs in runs/same_training/
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
out="$root/runs/same_training"
mkdir -p "$out"
for commit in "$@"; do
  c=$(git rev-parse --short "$commit")
  wt="$out/wt_$c"
  [ -d "$wt" ] || { git worktree add -f -q --detach "$wt" "$c" && ln -s "$root/data_cache" "$wt/data_cache"; }
  for mode in reference separate; do
    detach=$([ "$mode" = reference ] && echo false || echo true)
    [ -d "$out/$c/$mode/checkpoints/checkpoint-000000000300" ] && continue
    (cd "$wt" && OMP_NUM_THREADS=1 PYTHONPATH="$wt" "$root/.venv/bin/python" examples/sorl/train.py seed=3 \
      optim.gradient_steps=300 checkpoint.interval=300 eval.interval=0 eval.final=false eval.sweep.enabled=false \
      logger.progress=false optim.optimizer_mode=$mode loss.detach_next_action=$detach \
      "hydra.run.dir=$out/$c/$mode" > "$out/$c-$mode.log" 2>&1)
  done
done
"$root/.venv/bin/python" - "$out" $(for commit in "$@"; do git rev-parse --short "$commit"; done) <<'PY'
import sys
from pathlib import Path

import torch

from torchrl_sorl.checkpoint import read_checkpoint

out, commits = Path(sys.argv[1]), sys.argv[2:]


def tensors(state, prefix=""):
    if isinstance(state, torch.Tensor):
        return {prefix: state}
    return {k: v for key, value in state.items() for k, v in tensors(value, f"{prefix}/{key}").items()}


for mode in ("reference", "separate"):
    first = None
    for commit in commits:
        state = tensors(read_checkpoint(out / commit / mode / "checkpoints" / "checkpoint-000000000300",
                                        ["loss_module"])["loss_module"])
        if first is None:
            first = state
            print(f"{mode} {commit}: {len(state)} tensors (the baseline)")
            continue
        same = state.keys() == first.keys() and all(torch.equal(state[k], first[k]) for k in state)
        print(f"{mode} {commit}: {'bit-identical to ' + commits[0] if same else 'DIFFERS from ' + commits[0]}")
PY

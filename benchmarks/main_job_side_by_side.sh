#!/usr/bin/env bash
# The whole main job (examples/sorl/train.py, the embedded default) of two revisions side by side, one thread
# each, each in a fresh worktree with its own dataset generation; prints each job's wall time. Run it alone.
#   bash benchmarks/main_job_side_by_side.sh c993e0f HEAD        # base revision, new revision
# Both jobs use this checkout's .venv (PYTHONPATH points each at its own worktree). Logs: runs/side_by_side/.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
base=${1:?base revision}; new=${2:-HEAD}
out="$root/runs/side_by_side"
mkdir -p "$out"
run() {  # label revision
  local dir="$out/$1"
  rm -rf "$dir" && git worktree add -q --detach "$dir" "$2"
  local start end
  start=$(date +%s.%N)
  (cd "$dir" && OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONPATH="$dir" "$root/.venv/bin/python" \
      examples/sorl/train.py logger.progress=false > "$out/$1.log" 2>&1) || echo "$1: the job failed (see $out/$1.log)"
  end=$(date +%s.%N)
  echo "$1 ($(git rev-parse --short "$2")): $(echo "$end - $start" | bc) s" | tee -a "$out/times.txt"
  git worktree remove --force "$dir"
}
: > "$out/times.txt"
run base "$base" &
run new "$new" &
wait

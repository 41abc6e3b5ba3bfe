#!/usr/bin/env bash
# The GPU check (issue 18): on one lent CUDA GPU, in under 8 minutes and without a network,
#   1. the suite's CUDA tests (the CUDA-graph update against the eager one, the GPU sweep recipe's validation),
#   2. benchmarks/update_rate.py and benchmarks/latency.py on cuda at reference sizes (obs 28, action 5, 4 x 512),
#   3. a 2,000-update +sweep=paper_gpu job on one task and one seed (pointmaze-medium-navigate task 3, seed 0,
#      the reference 4 x 512 networks), on 100 episodes that the job first generates with OGBench's oracle-subgoal
#      procedure (the paper environments' files cannot be downloaded there; cube and scene could be generated
#      too, but their OGBench code needs dm_control, a 56 MB wheel that does not fit beside the others in what
#      travels to a lent machine),
#   4. a dated section with the figures, the GPU, torch and the CPU appended to benchmarks/RESULTS.md.
# Each step has its own time limit; a failed step does not stop the next ones; the summary names every step's
# outcome and the exit status is non-zero if any failed. Logs: runs/gpu_check/<UTC time>/ (gitignored).
#
#   bash benchmarks/gpu_check.sh             # on the GPU machine
#   bash benchmarks/gpu_check.sh --dry-run   # anywhere, no GPU: every command above parses (CI runs this)
#
# Python: $PYTHON if set, else .venv/bin/python if it has the packages, else python3 (the GPU image's, with a
# CUDA torch) plus the wheels in .whl/ that benchmarks/gpu_wheels.sh downloads beforehand on a machine with a
# network (torchrl, tensordict, hydra, ogbench, mujoco, ...), installed with pip --no-index into the log folder.
# GPU_CHECK_LOGS overrides the log folder; GPU_CHECK_RESULTS the file the section is appended to.
set -uo pipefail
cd "$(dirname "$0")/.."

DRY_RUN=0
for arg in "$@"; do
    case "$arg" in
        --dry-run) DRY_RUN=1 ;;
        -h|--help) sed -n '2,/^set /p' "$0" | grep '^#' | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "gpu_check.sh: unknown argument '$arg' (allowed: --dry-run, --help)" >&2; exit 2 ;;
    esac
done

STAMP="$(date -u +%Y-%m-%dT%H-%M-%SZ)"
LOGS="${GPU_CHECK_LOGS:-runs/gpu_check/$STAMP$([ "$DRY_RUN" = 1 ] && echo -dry-run)}"
RESULTS="${GPU_CHECK_RESULTS:-benchmarks/RESULTS.md}"
mkdir -p "$LOGS"
LOGS="$(cd "$LOGS" && pwd)"
STEPS="$LOGS/steps.tsv"
: > "$STEPS"
START=$SECONDS
WORKERS="$(nproc)"

# Time limits (seconds) of the steps on the GPU machine; each step is killed at its limit and the next one runs.
T_WHEELS=30
T_PYTHON=20
T_TESTS=60
T_UPDATE_RATE=80
T_LATENCY=100
T_SWEEP=170
T_REPORT=10
BUDGET=460   # and no step runs past this many seconds from the start (the report's 10 s kept for it): 7 min 40 s
[ "$DRY_RUN" = 0 ] || BUDGET=100000

# --- the commands: the real run and the dry run use these very arrays -----------------------------------------
# 1. Every test that skips without CUDA (tests/docs/test_gpu_check.py checks this list against tests/), and the
#    GPU recipe's config test, which validates the whole job on CUDA instead of expecting the device error.
CUDA_TESTS=(
    "tests/test_update_plain_tensors.py::test_cudagraph_update_equals_the_plain_update_on_cuda"
    "tests/sweep/test_launcher_configs.py::test_gpu_recipe_is_the_paper_sweep_on_cuda_with_the_fast_update"
)
PYTEST_ARGS=(-m pytest -p no:cacheprovider -q "${CUDA_TESTS[@]}")
# 2. Reference sizes are the benchmarks' defaults. update_rate: every eager, fused, bf16 and CUDA-graph row
#    (the torch.compile rows are left out: their warm-up alone would take the budget); latency: plain,
#    FastPolicy eager and compiled with CUDA graphs (reduce-overhead), 3 rounds.
UPDATE_RATE=(benchmarks/update_rate.py --device cuda --cudagraph --skip-compile --markdown "$LOGS/update_rate.md")
LATENCY=(benchmarks/latency.py --device cuda --mode reduce-overhead --rounds 3 --markdown "$LOGS/latency.md")
# 3. One job of the GPU recipe: one task, one seed (command-line values replace the sweep's lists), 2,000
#    updates, its data generated into the log folder, the M x N grid at 10 episodes per cell. hydra.mode=MULTIRUN
#    is `-m` written as an override, so that the dry run can compose this very command (Hydra refuses -m --cfg).
SWEEP=(examples/sorl/train.py hydra.mode=MULTIRUN +sweep=paper_gpu ogbench=pointmaze-medium-navigate task_id=3 seed=0
       optim.gradient_steps=2000 logger.log_interval=500 logger.progress=false
       task.generate.enabled=true task.generate.num_episodes=100 "task.generate.num_workers=$WORKERS"
       "task.dataset_dir=$LOGS/data" eval.sweep.num_episodes=10 "hydra.sweep.dir=$LOGS/sweep")
SWEEP_JOB="$LOGS/sweep/pointmaze-medium-navigate-singletask-task3-v0/seed0"

# --- helpers -----------------------------------------------------------------------------------------------
# step NAME LIMIT CMD...: run CMD under `timeout`, its output in $LOGS/NAME.log, the outcome in steps.tsv.
step() {
    local name="$1" limit="$2" t0=$SECONDS rc status left reserve
    shift 2
    reserve=$T_REPORT
    [ "$name" != report ] || reserve=0
    left=$((BUDGET - reserve - (SECONDS - START)))
    [ "$left" -ge "$limit" ] || limit=$left
    if [ "$limit" -lt 5 ]; then
        printf '%s\t%s\t0\t-\n' "$name" "skipped (the 8-minute budget is spent)" >> "$STEPS"
        echo "== $name: skipped (the 8-minute budget is spent)"
        return
    fi
    echo "== $name (limit ${limit} s): $*" > "$LOGS/$name.log"
    timeout -k 3 "$limit" "$@" >> "$LOGS/$name.log" 2>&1
    rc=$?
    case $rc in
        0) status=passed ;;
        124|137) status="timed out after ${limit} s" ;;
        *) status="failed (exit $rc)" ;;
    esac
    printf '%s\t%s\t%s\t%s\n' "$name" "$status" "$((SECONDS - t0))" "$LOGS/$name.log" >> "$STEPS"
    { echo "$name: $status in $((SECONDS - t0)) s"
      [ $rc = 0 ] || tail -n 15 "$LOGS/$name.log" | sed 's/^/   | /'; } | cat
}

NEEDED="import torch, torchrl, tensordict, hydra, omegaconf, ogbench, mujoco, gymnasium, pytest, torchrl_sorl"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl
export TORCHRL_SORL_CACHE="$LOGS/cache"   # the converted dataset stays in the log folder
has_packages() { timeout 60 "$1" -c "$NEEDED" > /dev/null 2>&1; }
has_cuda() { timeout 60 "$1" -c "import torch; assert torch.cuda.is_available()" > /dev/null 2>&1; }

# --- the run -------------------------------------------------------------------------------------------------
echo "gpu_check: $([ "$DRY_RUN" = 1 ] && echo "dry run" || echo "run"), logs in $LOGS"
if [ -n "${PYTHON:-}" ]; then
    PY="$PYTHON"
elif [ -x .venv/bin/python ] && has_packages .venv/bin/python && { [ "$DRY_RUN" = 1 ] || has_cuda .venv/bin/python; }; then
    PY=.venv/bin/python
else
    PY=python3
    if ! has_packages "$PY" && compgen -G ".whl/*.whl" > /dev/null; then
        step wheels "$T_WHEELS" "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
            --target "$LOGS/site" .whl/*.whl
        export PYTHONPATH="$LOGS/site:$PYTHONPATH"
    fi
fi
PYTHON_CHECK=("$PY" -c "$NEEDED; import platform; print(platform.python_version(), 'torch', torch.__version__, \
'cuda', torch.version.cuda, torch.cuda.is_available(), 'torchrl', torchrl.__version__, 'tensordict', \
tensordict.__version__, 'hydra', hydra.__version__)")

if [ "$DRY_RUN" = 1 ]; then
    # The exact commands, checked without running them: pytest collects the node ids (exit 4 or 5 when one is
    # missing), the benchmarks parse their arguments and exit (--parse-only), Hydra composes the job (--cfg all)
    # and it is one job.
    # Side by side, as none depends on another; then the report, into the log folder.
    step python 120 "${PYTHON_CHECK[@]}" &
    step cuda-tests 120 "$PY" "${PYTEST_ARGS[@]}" --collect-only &
    step update-rate 120 "$PY" "${UPDATE_RATE[@]}" --parse-only &
    step latency 120 "$PY" "${LATENCY[@]}" --parse-only &
    step sweep 120 "$PY" "${SWEEP[@]}" --cfg all &
    wait
    # the composed config, hydra's included, is what the sweep records in multirun.yaml: it must make one job
    tail -n +2 "$LOGS/sweep.log" > "$LOGS/sweep-multirun.yaml"
    step sweep-jobs 120 "$PY" benchmarks/gpu_check_report.py --one-job "$LOGS/sweep-multirun.yaml"
    step report 120 "$PY" benchmarks/gpu_check_report.py "$LOGS" --job "$SWEEP_JOB" --results "$LOGS/RESULTS.md" --dry-run
else
    if ! timeout 60 "$PY" -c "import torch; assert torch.cuda.is_available()" 2> /dev/null; then
        echo "gpu_check: $PY sees no CUDA device (on a machine without a GPU run: bash $0 --dry-run)" >&2
        printf 'cuda\tfailed (no CUDA device)\t0\t-\n' >> "$STEPS"
    else
        timeout 20 nvidia-smi > "$LOGS/nvidia-smi.txt" 2>&1
        step python "$T_PYTHON" "${PYTHON_CHECK[@]}"
        step cuda-tests "$T_TESTS" "$PY" "${PYTEST_ARGS[@]}"
        step update-rate "$T_UPDATE_RATE" "$PY" "${UPDATE_RATE[@]}"
        step latency "$T_LATENCY" "$PY" "${LATENCY[@]}"
        step sweep "$T_SWEEP" "$PY" "${SWEEP[@]}"
        step report "$T_REPORT" "$PY" benchmarks/gpu_check_report.py "$LOGS" --job "$SWEEP_JOB" --results "$RESULTS"
    fi
fi

echo
echo "gpu_check summary ($((SECONDS - START)) s in all; logs in $LOGS):"
failed=0
while IFS=$'\t' read -r name status seconds log; do
    printf '  %-12s %-28s %5s s  %s\n' "$name" "$status" "$seconds" "$log"
    [ "$status" = passed ] || failed=$((failed + 1))
done < "$STEPS"
if [ "$failed" -gt 0 ]; then
    echo "gpu_check: $failed step(s) did not pass"
    exit 1
fi
echo "gpu_check: every step passed$([ "$DRY_RUN" = 1 ] || echo "; figures appended to $RESULTS")"

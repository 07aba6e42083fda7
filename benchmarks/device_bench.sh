#!/usr/bin/env bash
# The GPU-box benchmark set of the closing notes, one command (device tool: run from the repository root with
# the wheels of .whl (or .whl-env, without orbax/tensorstore/h5py, enough for env and solver) installed, see
# docs/benchmarks.md). Writes JSON lines to ${OUT:-.}/bench.jsonl.
#   bash benchmarks/device_bench.sh [dt] [env] [solver] [all]      (default: all = dt env)
# dt:     DT update at paper size in float32 and bfloat16 (benchmarks/dt_throughput.py) and OSRL's CDT at the
#         same size on the same card (benchmarks/osrl_cdt.py, needs osrl-lib + torch).
# env:    env steps/s of every velocity robot and four navigation tasks at batch 1, 256, 4096 (ENV_TASKS, ENV_BATCH,
#         default task options).
# solver: env steps/s of SOLVER_TASKS at batch SOLVER_BATCH (default 4096) under each of SOLVER_VARIANTS
#         (space-separated; "default", or comma-separated task options; by default MuJoCo's ls_iterations 50,
#         JAX's default (TF32) matmuls, and both; see envs.base.MjxEnv).
# Every env and solver timing is compiled first, all in parallel processes into a persistent cache, then timed
# one after another on the quiet device (env before solver; ENV_STEPS=100, ENV_REPEATS=3; WARM_LIMIT and
# ENV_LIMIT cap the two phases in seconds). With dt, the DT benchmarks (GPU-bound, ours first, then OSRL's)
# are timed while the env compiles (CPU only) run, so that the whole set fits one 10-minute device call.
set -u
OUT=${OUT:-.}
WHAT=" ${*:-all} "
[[ $WHAT == *" all "* ]] && WHAT="$WHAT dt env "
CACHE=${CACHE:-/tmp/copdt-bench-cache}
ENV_TASKS=${ENV_TASKS:-"AntVelocityV1 HalfCheetahVelocityV1 HopperVelocityV1 SwimmerVelocityV1 Walker2dVelocityV1 PointGoal1 PointButton1 CarGoal1 CarButton1"}
SOLVER_TASKS=${SOLVER_TASKS:-"HopperVelocityV1 AntVelocityV1 CarButton1"}
SOLVER_VARIANTS=${SOLVER_VARIANTS:-"ls_iterations=50 matmul_precision=none ls_iterations=50,matmul_precision=none"}
SOLVER_BATCH=${SOLVER_BATCH:-4096}
LOG=$OUT/bench.jsonl
export PYTHONUNBUFFERED=1
groups=()  # timing groups "tasks|variant|batches", in timing order; one timing process each
if [[ $WHAT == *" env "* ]]; then
  groups+=("$ENV_TASKS|default|${ENV_BATCH:-1 256 4096}")
fi
if [[ $WHAT == *" solver "* ]]; then
  for v in $SOLVER_VARIANTS; do groups+=("$SOLVER_TASKS|$v|$SOLVER_BATCH"); done
fi
env_args() {  # tasks|variant|batches -> env_throughput.py arguments
  local tasks variant batches opts=()
  IFS='|' read -r tasks variant batches <<< "$1"
  if [[ $variant != default ]]; then
    IFS=',' read -ra kv <<< "$variant"
    for o in "${kv[@]}"; do opts+=(--option "$o"); done
  fi
  echo --tasks $tasks --batch $batches "${opts[@]}"
}
n=0
for g in "${groups[@]}"; do
  IFS='|' read -r tasks rest <<< "$g"
  for t in $tasks; do  # one compile process per task of each group
    n=$((n + 1))
    # no GPU-memory preallocation: these processes run beside the DT benchmarks (which take 75% of the card)
    XLA_PYTHON_CLIENT_PREALLOCATE=false timeout "${WARM_LIMIT:-300}" python benchmarks/env_throughput.py \
      $(env_args "$t|$rest") --steps "${ENV_STEPS:-100}" --compile-only --compile-cache "$CACHE" \
      > "$OUT/warm_${n}_$t.log" 2>&1 &
  done
done
if [[ -n ${EXTRA:-} ]]; then  # an extra job run during the (CPU-bound) compile phase, e.g. a training run
  timeout "${EXTRA_LIMIT:-240}" bash -c "$EXTRA" > "$OUT/extra.log" 2>&1
fi
if [[ $WHAT == *" dt "* ]]; then
  for dtype in float32 bfloat16; do
    python benchmarks/dt_throughput.py --preset paper --dtype $dtype --skip act act_batch | tee -a "$LOG"
  done
  python benchmarks/osrl_cdt.py --batch 1024 --context 20 --embed 512 | tee -a "$LOG"
fi
wait
end=$(( $(date +%s) + ${ENV_LIMIT:-180} ))
for g in "${groups[@]}"; do
  left=$(( end - $(date +%s) ))
  (( left > 0 )) || { echo "ENV_LIMIT reached before $g" >&2; break; }
  timeout "$left" python benchmarks/env_throughput.py $(env_args "$g") \
    --steps "${ENV_STEPS:-100}" --repeats "${ENV_REPEATS:-3}" --compile-cache "$CACHE" | tee -a "$LOG"
done

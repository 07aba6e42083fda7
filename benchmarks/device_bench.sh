#!/usr/bin/env bash
# The GPU-box benchmark set of the closing notes, one command (device tool: run from the repository root with
# the wheels of .whl installed, see README "Benchmarks"). Writes JSON lines to ${OUT:-.}/bench.jsonl.
#   bash benchmarks/device_bench.sh [dt|env|all]
# dt:  DT update at paper size in float32 and bfloat16 (benchmarks/dt_throughput.py) and OSRL's CDT at the
#      same size on the same card (benchmarks/osrl_cdt.py, needs osrl-lib + torch).
# env: env steps/s of every velocity robot and four navigation tasks at batch 1, 256, 4096; compiled first in
#      parallel processes into a persistent cache, then timed one after another on the quiet device
#      (ENV_TASKS, ENV_STEPS=100, ENV_REPEATS=3; WARM_LIMIT and ENV_LIMIT cap the two phases in seconds).
# all: both in one call; the env compiles (CPU only) run while the DT benchmarks (GPU-bound, ours first, then
#      OSRL's) are timed, so that the whole set fits one 10-minute device call.
set -u
OUT=${OUT:-.}
WHAT=${1:-all}
CACHE=${CACHE:-/tmp/copdt-bench-cache}
ENV_TASKS=${ENV_TASKS:-"AntVelocityV1 HalfCheetahVelocityV1 HopperVelocityV1 SwimmerVelocityV1 Walker2dVelocityV1 PointGoal1 PointButton1 CarGoal1 CarButton1"}
LOG=$OUT/bench.jsonl
export PYTHONUNBUFFERED=1
if [[ $WHAT == env || $WHAT == all ]]; then
  for t in $ENV_TASKS; do
    # no GPU-memory preallocation: these processes run beside the DT benchmarks (which take 75% of the card)
    XLA_PYTHON_CLIENT_PREALLOCATE=false timeout "${WARM_LIMIT:-300}" python benchmarks/env_throughput.py \
      --tasks "$t" --batch 1 256 4096 \
      --compile-only --compile-cache "$CACHE" > "$OUT/warm_$t.log" 2>&1 &
  done
fi
if [[ -n ${EXTRA:-} ]]; then  # an extra job run during the (CPU-bound) compile phase, e.g. a training run
  timeout "${EXTRA_LIMIT:-240}" bash -c "$EXTRA" > "$OUT/extra.log" 2>&1
fi
if [[ $WHAT == dt || $WHAT == all ]]; then
  for dtype in float32 bfloat16; do
    python benchmarks/dt_throughput.py --preset paper --dtype $dtype --skip act act_batch | tee -a "$LOG"
  done
  python benchmarks/osrl_cdt.py --batch 1024 --context 20 --embed 512 | tee -a "$LOG"
fi
wait
if [[ $WHAT == env || $WHAT == all ]]; then
  timeout "${ENV_LIMIT:-180}" python benchmarks/env_throughput.py --tasks $ENV_TASKS --batch 1 256 4096 \
    --steps "${ENV_STEPS:-100}" --repeats "${ENV_REPEATS:-3}" \
    --compile-cache "$CACHE" | tee -a "$LOG"
fi

#!/usr/bin/env bash
# CoPDT configurations trained and evaluated side by side on one GPU, in one call (device tool; results of
# 2026-12-22 in docs/benchmarks.md, "CoPDT trained and evaluated on the bundled data on an H100").
#   OUT=$OUT DEADLINE=540 DATA=data/bundled EVAL_ARGS="--episodes 20 --seeds 0 1 2" \
#     bash benchmarks/device_copdt.sh "m30k=--set dt.embed_dim=128 --set dt.batch_size=256 --set dt.steps=30000" \
#       "quick5=--steps-scale 5"
# Each item is NAME=TRAIN_ARGS: a run name (letters, digits, '_', '.', '-'; each once) and its `copdt train`
# options (a word list, after `--data DATA --out RUN --no-progress`); TRAIN_ARGS starting with "bc-safe" train
# the BC-Safe baseline instead (`copdt bc-safe --data DATA --out RUN` and the rest, e.g. "bc=bc-safe --steps
# 100000"), evaluated the same way. Every item is checked before anything
# starts. All items train at once, with XLA_PYTHON_CLIENT_PREALLOCATE=false (with JAX's default, 75% of the
# card's memory a process, the third of three processes failed with "Failed to initialize BLASLT support");
# each run is evaluated (`copdt eval RUN/model EVAL_ARGS`, budgets 10/20/40/80 by default) as soon as its
# training ends. TRAIN_LIMIT (default DEADLINE - 120) stops a training that runs longer; at DEADLINE seconds
# after the start whatever still runs is stopped. Back in $OUT: copdt.tar.gz (every run's logs, model and
# eval reports, no checkpoints: a model of the quick preset is about 3 MB) and, printed, each run's tables
# (per task, then cost and reward returns per budget: eval/table.md).
# REGENERATE="data/behaviour/PointCircle1 ..." first regenerates those kept runs' datasets, all at once
# (`copdt regenerate RUN --out REGEN_DIR --no-plot`, REGEN_DIR default /tmp/copdt_data), and trains on them
# instead of DATA; the regenerations share the DEADLINE and TRAIN_LIMIT then counts from their end. The
# HDF5 files stay on the machine (tens of MB each); their cards (.json) and logs come back in the tarball.
set -u
# shellcheck source=benchmarks/deadline.sh
source "$(dirname "$0")/deadline.sh"
OUT=${OUT:-.}
DEADLINE=${DEADLINE:-540}
check_deadline device_copdt.sh "$DEADLINE"
TRAIN_LIMIT=${TRAIN_LIMIT:-$(( DEADLINE - 120 ))}
DATA=${DATA:-data/bundled}
REGENERATE=${REGENERATE:-}
REGEN_DIR=${REGEN_DIR:-/tmp/copdt_data}
RUNS=${RUNS:-/tmp/copdt_runs}
PY=${PYTHON:-python}
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
start=$(date +%s)
(( $# )) || { echo "device_copdt.sh: no items (NAME=TRAIN_ARGS ...)"; exit 2; }
# shellcheck disable=SC2086  # DATA is a word list
for d in $DATA; do [[ -e $d ]] || { echo "device_copdt.sh: DATA $d does not exist"; exit 2; }; done
# shellcheck disable=SC2086  # REGENERATE is a word list
for r in $REGENERATE; do
  [[ -f $r/recording.json ]] || { echo "device_copdt.sh: REGENERATE $r is not a kept run (no $r/recording.json)"; exit 2; }
done
(( TRAIN_LIMIT > 0 && TRAIN_LIMIT <= DEADLINE )) || { echo "device_copdt.sh: TRAIN_LIMIT $TRAIN_LIMIT is not in 1..DEADLINE ($DEADLINE)"; exit 2; }
names=" "
for item in "$@"; do
  name=${item%%=*}
  if [[ $item != *=* || ! $name =~ ^[A-Za-z0-9_.-]+$ ]]; then
    echo "device_copdt.sh: item '$item' is not NAME=TRAIN_ARGS (NAME of letters, digits, _ . -)"; exit 2
  fi
  [[ $names == *" $name "* ]] && { echo "device_copdt.sh: run name '$name' given twice"; exit 2; }
  names+="$name "
done
mkdir -p "$RUNS"
if [[ -n $REGENERATE ]]; then
  rm -rf "${REGEN_DIR:?}"; mkdir -p "$REGEN_DIR" "$RUNS/data"
  pids=()
  for r in $REGENERATE; do
    ( t0=$(date +%s)
      $PY -m train.cli regenerate "$r" --out "$REGEN_DIR" --no-plot
      echo "[regenerate $(basename "$r")] exit status $? after $(( $(date +%s) - t0 )) s" ) > "$RUNS/data/$(basename "$r").log" 2>&1 &
    pids+=($!)
  done
  wait_for_jobs "$start" "$DEADLINE" "${pids[@]}"
  cp "$REGEN_DIR"/*.json "$RUNS/data/" 2>/dev/null
  tail -q -n 2 "$RUNS"/data/*.log
  DATA=$REGEN_DIR
  left=$(( DEADLINE - ($(date +%s) - start) - 120 ))
  (( TRAIN_LIMIT > left )) && TRAIN_LIMIT=$left
  (( TRAIN_LIMIT > 0 )) || { echo "device_copdt.sh: no time left to train after the regenerations"; TRAIN_LIMIT=1; }
fi
pids=()
for item in "$@"; do
  name=${item%%=*} args=${item#*=}
  run=$RUNS/$name
  rm -rf "${run:?}"
  # shellcheck disable=SC2086  # DATA, args and EVAL_ARGS are word lists
  ( t0=$(date +%s)
    if [[ $args == bc-safe* ]]; then  # the BC-Safe baseline: `copdt bc-safe` with the rest of the item
      timeout "$TRAIN_LIMIT" $PY -m train.cli bc-safe --data $DATA --out "$run" ${args#bc-safe}
    else
      timeout "$TRAIN_LIMIT" $PY -m train.cli train --data $DATA --out "$run" $args --no-progress
    fi
    echo "[$name] training exit status $? after $(( $(date +%s) - t0 )) s"
    [[ -d $run/model ]] && $PY -m train.cli eval "$run/model" ${EVAL_ARGS:---episodes 20 --seeds 0 1 2} --out "$run/eval"
    echo "[$name] done after $(( $(date +%s) - t0 )) s" ) > "$RUNS/$name.log" 2>&1 &
  pids+=($!)
done
wait_for_jobs "$start" "$DEADLINE" "${pids[@]}"
tar czf "$OUT/copdt.tar.gz" --exclude=checkpoints -C "$(dirname "$RUNS")" "$(basename "$RUNS")"
echo "total wall $(( $(date +%s) - start )) s"
for item in "$@"; do
  name=${item%%=*}
  echo "== $name: ${item#*=}"
  grep -h "^\[codecs\]\|^\[prompt\]\|^\[policy\]\|^\[bc-safe\]\|exit status\|done after\|rror" "$RUNS/$name.log" | tail -n 8
  [[ -f $RUNS/$name/eval/table.md ]] && cat "$RUNS/$name/eval/table.md"
done

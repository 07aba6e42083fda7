#!/usr/bin/env bash
# Re-record kept behaviour runs with more roll-outs on the GPU box (device tool; recording only, no training).
#   OUT=$OUT DEADLINE=560 bash benchmarks/device_rerecord.sh \
#       PointButton2:32:30:data/behaviour-partial/PointButton2/h200-20261220 CarButton1:48:40:DIR[,DIR2...]
# Each item is TASK:EPISODES_PER_SNAPSHOT:MAX_PER_BIN:RUN_DIR[,RUN_DIR...][:SPENDER] (several runs are pooled,
# as `copdt record --snapshots DIR DIR` pools them; SPENDER, a plain agent's snapshot_*.npz such as an
# unconstrained runner's last, adds budget-spending episodes, `--spend-with`, with SPEND_ARGS, e.g.
# "--spend-episodes 10 --spend-max 120 --spend-at end"); REC_ARGS adds options for every item (e.g.
# "--noise-levels 0,0.1,0.2"). The items record in parallel, each into /tmp/rerecord/TASK: not under the
# working tree, which the device tool sends again at every call (a warm machine keeps /tmp). At DEADLINE seconds whatever still
# runs is stopped. Back in $OUT: rerecord.tar.gz with every finished recording's card and manifest (.json,
# .md; no HDF5, which regenerates from the same command) and one log per task (its last lines hold the
# quality bar).
set -u
# shellcheck source=benchmarks/deadline.sh
source "$(dirname "$0")/deadline.sh"
OUT=${OUT:-.}
DEADLINE=${DEADLINE:-560}
check_deadline device_rerecord.sh "$DEADLINE"
DEST=/tmp/rerecord
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
start=$(date +%s)
mkdir -p "$DEST"
(( $# )) || { echo "device_rerecord.sh: no items (TASK:EPISODES_PER_SNAPSHOT:MAX_PER_BIN:RUN_DIR[,RUN_DIR...])"; exit 2; }
for item in "$@"; do  # every item checked before any recording starts
  IFS=: read -r task episodes max_per_bin dirs spender <<< "$item"
  if [[ -z $task || ! $episodes =~ ^[0-9]+$ || ! $max_per_bin =~ ^[0-9]+$ || -z $dirs ]]; then
    echo "device_rerecord.sh: item '$item' is not TASK:EPISODES_PER_SNAPSHOT:MAX_PER_BIN:RUN_DIR[,RUN_DIR...][:SPENDER]"; exit 2
  fi
  [[ -z $spender || -f $spender ]] || { echo "device_rerecord.sh: item '$item': spender $spender is not a file"; exit 2; }
  IFS=, read -r -a runs <<< "$dirs"
  for d in "${runs[@]}"; do
    [[ -f $d/config.json ]] || { echo "device_rerecord.sh: item '$item': $d is not a behaviour run (no config.json)"; exit 2; }
  done
done
pids=()
for item in "$@"; do
  IFS=: read -r task episodes max_per_bin dirs spender <<< "$item"
  IFS=, read -r -a runs <<< "$dirs"
  spend=()
  # shellcheck disable=SC2206  # SPEND_ARGS is a word list
  [[ -n $spender ]] && spend=(--spend-with "$spender" ${SPEND_ARGS:-})
  rm -rf "${DEST:?}/$task"
  # shellcheck disable=SC2086  # REC_ARGS is a word list
  ( python -m train.record --task "$task" --snapshots "${runs[@]}" --out "$DEST/$task" \
      --episodes-per-snapshot "$episodes" --max-per-bin "$max_per_bin" --no-plot "${spend[@]}" ${REC_ARGS:-}
    echo "[$task] recording exit status $? after $(( $(date +%s) - start )) s" ) > "$DEST/$task.log" 2>&1 &
  pids+=($!)
done
wait_for_jobs "$start" "$DEADLINE" "${pids[@]}"
tar czf "$OUT/rerecord.tar.gz" --exclude='*.hdf5' -C /tmp rerecord
ls -la "$OUT"
echo "total wall $(( $(date +%s) - start )) s"
for log in "$DEST"/*.log; do echo "== $log"; grep -h "episodes in\|kept,\|exit status\|Error" "$log" | tail -n 5; done
# The quality bar of every recording, from the manifests: in the call's printed output too, which comes back
# even when rerecord.tar.gz does not.
python benchmarks/summarize_records.py "$DEST" 2>&1 | tail -n 40

#!/usr/bin/env bash
# Unconstrained runners, then budget-spending recordings of kept runs with them, in one call on the GPU box
# (device tool; docs/datasets.md "Behaviour agents", budget-spending episodes; for robots with 0.05 s steps:
# HalfCheetah, Ant; on Walker2d and Hopper 80 steps are too short to sprint in).
#   OUT=$OUT TRAIN_LIMIT=330 DEADLINE=580 WARMUP=10 RUNNER_ARGS="--ppo num_envs=2048 --ppo unroll_length=16 \
#     --ppo num_minibatches=16 --ppo update_epochs=4 --ppo hidden_sizes=64,64 --ppo num_updates=3000" \
#     SPEND_ARGS="--spend-episodes 10 --spend-max 120 --spend-at end" bash benchmarks/device_spend.sh \
#     AntVelocityV1:10:10:RUN_DIR_V1[:INIT] AntVelocityV0:10:10:RUN_DIR_V0:@AntVelocityV1 ...
# (on 2026-12-22 the Ant runner trained at 29.5k env steps/s alone on an H100, and the three Ant recordings
# took 218-224 s at once after it: leave them that long before DEADLINE.)
# Each item is TASK:EPISODES_PER_SNAPSHOT:MAX_PER_BIN:RUN_DIR[,RUN_DIR...][:INIT|:@OTHER]; with :@OTHER the
# item trains no runner of its own and records with the runner of item OTHER (a task whose reward is the same,
# as Ant V0 and V2 with V1's: one runner alone on the card learns faster than three beside each other). Else
# its task gets a runner: a PPO agent with the cost limit at 1000 (never binding), RUNNER_ARGS on top of the
# gpu preset, written to $RUNNERS/TASK/seed0 (default runs/runners) and warm-started from INIT (a runner
# snapshot of an earlier call, kept in the tree) when given, its fresh critics learning alone for WARMUP
# updates (default 40: with 5, a Walker2d runner fell more and more once its actor moved, docs/datasets.md).
# RUN_DIR may name the item's own runner folder, $RUNNERS/TASK/seed0, to pool the runner's snapshots into the
# recording (it exists once the runners stop; on 2026-12-22, CarGoal1 and CarCircle2 with --spend-at start).
# The runners train in parallel and stop themselves about 60 s before TRAIN_LIMIT. Then device_rerecord.sh
# records every item's runs with its runner's last snapshot as the spender (SPEND_ARGS), until DEADLINE
# seconds after the start. Back in $OUT: runners.tar.gz (snapshots, metrics and config of each runner; no
# checkpoint), runner logs, and device_rerecord.sh's rerecord.tar.gz and summary.
set -u
# shellcheck source=benchmarks/deadline.sh
source "$(dirname "$0")/deadline.sh"
OUT=${OUT:-.}
TRAIN_LIMIT=${TRAIN_LIMIT:-330}
DEADLINE=${DEADLINE:-570}
check_deadline device_spend.sh "$DEADLINE"
RUNNERS=${RUNNERS:-runs/runners}
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
start=$(date +%s)
(( $# )) || { echo "device_spend.sh: no items (TASK:EPISODES_PER_SNAPSHOT:MAX_PER_BIN:RUN_DIR[,RUN_DIR...][:INIT|:@OTHER])"; exit 2; }
for item in "$@"; do  # every item checked before anything trains
  IFS=: read -r task episodes max_per_bin dirs init <<< "$item"
  if [[ -z $task || ! $episodes =~ ^[0-9]+$ || ! $max_per_bin =~ ^[0-9]+$ || -z $dirs ]]; then
    echo "device_spend.sh: item '$item' is not TASK:EPISODES_PER_SNAPSHOT:MAX_PER_BIN:RUN_DIR[,RUN_DIR...][:INIT|:@OTHER]"; exit 2
  fi
  if [[ $init == @* ]]; then
    own=0
    for other in "$@"; do
      IFS=: read -r t _ _ _ i <<< "$other"
      [[ $t == "${init#@}" && $i != @* ]] && own=1
    done
    (( own )) || { echo "device_spend.sh: item '$item': no item of task ${init#@} trains a runner"; exit 2; }
  else
    [[ -z $init || -f $init ]] || { echo "device_spend.sh: item '$item': INIT $init is not a file"; exit 2; }
  fi
done
mkdir -p logs
pids=()
for item in "$@"; do
  IFS=: read -r task _ _ _ init <<< "$item"
  [[ $init == @* ]] && continue
  warm=()
  [[ -n $init ]] && warm=(--ppo "init_from=$init" --ppo "critic_warmup_updates=${WARMUP:-40}")
  # shellcheck disable=SC2086  # RUNNER_ARGS is a word list
  ( timeout "$TRAIN_LIMIT" python benchmarks/record_all.py --tasks "$task" --runs "$RUNNERS" --skip-record \
      --time-limit "$(( TRAIN_LIMIT > 120 ? TRAIN_LIMIT - 60 : TRAIN_LIMIT / 2 ))" \
      --ppo cost_limit_start=1000 --ppo cost_limit_end=1000 ${RUNNER_ARGS:-} "${warm[@]}"
    echo "[$task] runner exit status $? after $(( $(date +%s) - start )) s" ) > "logs/runner-$task.log" 2>&1 &
  pids+=($!)
done
wait_for_jobs "$start" "$TRAIN_LIMIT" "${pids[@]}"
tar czf "$OUT/runners.tar.gz" --exclude=checkpoint "$RUNNERS" logs 2>/dev/null
items=()
for item in "$@"; do
  IFS=: read -r task episodes max_per_bin dirs init <<< "$item"
  runner=$task
  [[ $init == @* ]] && runner=${init#@}
  last=$(ls "$RUNNERS/$runner/seed0"/snapshot_*.npz 2>/dev/null | tail -n 1)
  if [[ -z $last ]]; then echo "[$task] the runner of $runner wrote no snapshot: not recorded"; continue; fi
  echo "[$task] spender $last: $(tail -n 1 "$RUNNERS/$runner/seed0/metrics.jsonl" | cut -c1-200)"
  items+=("$task:$episodes:$max_per_bin:$dirs:$last")
done
(( ${#items[@]} )) || exit 1
OUT=$OUT DEADLINE=$(( DEADLINE - ($(date +%s) - start) )) bash "$(dirname "$0")/device_rerecord.sh" "${items[@]}"

#!/usr/bin/env bash
# Behaviour agents + datasets on the GPU box, several tasks at once on one card (device tool).
#   OUT=/path TIME_LIMIT=330 DEADLINE=560 bash benchmarks/device_record.sh \
#       HopperVelocityV1 "CarButton1@num_envs=512+num_updates=40" ...
# Each task runs in its own process: benchmarks/record_all.py --skip-record trains it (PPO-Lagrangian, gpu
# preset; PPO_ARGS overrides for every task, e.g. PPO_ARGS="--ppo num_updates=300 --ppo snapshot_every=10",
# and `TASK@FIELD=VALUE+FIELD=VALUE` overrides for one task, applied after PPO_ARGS) and is stopped at
# TIME_LIMIT seconds if still running (it stops itself with a checkpoint ~90 s before; RESUME=1 makes a
# later call continue the runs it finds in $RUNS, default runs/behaviour/); then record_all.py --skip-train records the snapshots it wrote
# (recording options in REC_ARGS, e.g. REC_ARGS="--episodes-per-snapshot 10 --no-plot"). At DEADLINE seconds
# after the start, whatever still runs is stopped and everything is packed, so that the device call returns
# within its limit.
# Back in $OUT (at most 8 files): records.tar.gz (or records.tar.gz.part-aa, -ab, ... of 15 MiB each;
# `cat records.tar.gz.part-* | tar xz`) with every task's snapshots, metrics, dataset card, manifest and
# stats (no HDF5: the datasets regenerate from the snapshots with `python benchmarks/record_all.py --tasks T
# --skip-train`); checkpoints.tar.gz(.part-*) with the checkpoint/ of any run cut off before its last update
# (what RESUME=1 continues; it unpacks over records.tar.gz's $RUNS), only if it fits beside the records in
# CKPT_MAX_MB; logs.tar.gz, one log per task.
# RUNS=DIR and DATA=DIR (default data/gpu) put the runs and recordings elsewhere, e.g. a second call on the
# warm machine whose runs warm-start from the first call's (init_from=runs/behaviour/...) under the same names.
set -u
# shellcheck source=benchmarks/deadline.sh
source "$(dirname "$0")/deadline.sh"
OUT=${OUT:-.}
TIME_LIMIT=${TIME_LIMIT:-480}
DEADLINE=${DEADLINE:-570}
check_deadline device_record.sh "$DEADLINE"
RUNS=${RUNS:-runs/behaviour}   # where the runs go (a second call on a warm machine can keep the first call's apart)
DATA=${DATA:-data/gpu}
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
start=$(date +%s)
rm -f /tmp/records.tar.gz /tmp/checkpoints.tar.gz  # a warm machine keeps an earlier call's
# Fail in seconds, not after the first compiled chunk, when a package is missing (behaviour training
# checkpoints with orbax; the GPU image provides it, the carried wheels provide MuJoCo, MJX and brax).
python -c "import orbax.checkpoint, mujoco.mjx, brax, flax, optax, h5py" || {
  echo "device_record.sh: a required package is missing on this machine (see the import error above)"; exit 2; }
mkdir -p logs
pids=()
for arg in "$@"; do
  t=${arg%%@*}
  task_args=()
  if [[ $arg == *@* ]]; then
    IFS='+' read -r -a items <<< "${arg#*@}"
    for item in "${items[@]}"; do task_args+=(--ppo "$item"); done
  fi
  (
    t0=$(date +%s)
    # Training under TIME_LIMIT (a cut-off run keeps the snapshots it has written), then the recording.
    # shellcheck disable=SC2086  # PPO_ARGS / REC_ARGS are word lists
    # --time-limit stops cleanly with a checkpoint ~90 s before TIME_LIMIT (start-up + the last chunk);
    # timeout is the backstop. RESUME=1 continues runs carried in $RUNS from an earlier call.
    timeout "$TIME_LIMIT" python benchmarks/record_all.py --tasks "$t" --runs "$RUNS" --skip-record \
      --time-limit "$(( TIME_LIMIT > 180 ? TIME_LIMIT - 90 : TIME_LIMIT / 2 ))" ${RESUME:+--resume} \
      ${PPO_ARGS:-} "${task_args[@]}"
    echo "[$t] training exit status $? after $(( $(date +%s) - t0 )) s (124: cut off at TIME_LIMIT)"
    # shellcheck disable=SC2086
    python benchmarks/record_all.py --tasks "$t" --out "$DATA/$t" --runs "$RUNS" --skip-train \
      ${REC_ARGS:-}
    echo "[$t] recording exit status $? (0: the quality bar passed, 1: it did not)"
    echo "[$t] wall $(( $(date +%s) - t0 )) s"
  ) > "logs/$t.log" 2>&1 &
  pids+=($!)
done
wait_for_jobs "$start" "$DEADLINE" "${pids[@]}"
sleep 2
nvidia-smi --query-gpu=name,memory.used --format=csv 2>/dev/null
tar czf "$OUT/logs.tar.gz" logs
# A finished run's checkpoint/ (tens of MB at 1,024 envs) is of no further use; an unfinished one's comes
# back so that a later call can carry it and continue with RESUME=1.
RUNS=$RUNS python - <<'PY'
import json, os, pathlib, shutil
from train.snapshots import snapshot_name
for ck in pathlib.Path(os.environ["RUNS"]).glob("*/*/checkpoint"):
    total = json.loads((ck.parent / "config.json").read_text())["config"]["num_updates"]
    if (ck.parent / f"{snapshot_name(total)}.npz").exists():  # the last update's snapshot: finished
        shutil.rmtree(ck)
    else:
        print(f"keeping {ck} (run not finished: {total} updates planned)")
PY
# Snapshots, metrics and cards first and apart from the checkpoints. The device tool returns at most 8 files of
# 16 MiB, 64 MiB together, and drops whole files past that (on 2026-12-20 seven 15 MiB checkpoint parts
# crowded records.tar.gz out). So records.tar.gz always goes in, and the checkpoints only if they fit beside
# it in CKPT_MAX_MB (default 45); otherwise they stay in $RUNS on the machine, where RESUME=1 on the warm
# machine still finds them (a later, fresh machine gets them only if they are carried back, under 64 MiB).
CKPT_MAX_MB=${CKPT_MAX_MB:-45}
tar czf /tmp/records.tar.gz --exclude='*.hdf5' --exclude=checkpoint "$RUNS" "$DATA" 2>/dev/null
ckpts=$(find "$RUNS" -mindepth 3 -maxdepth 3 -type d -name checkpoint 2>/dev/null)
# shellcheck disable=SC2086  # $ckpts is a word list of directories
[ -n "$ckpts" ] && tar czf /tmp/checkpoints.tar.gz $ckpts
ship() {  # FILE NAME: into $OUT whole or as 15 MiB parts
  if (( $(stat -c %s "$1") > 15 * 1024 * 1024 )); then split -b 15M "$1" "$OUT/$2.part-"; else cp "$1" "$OUT/$2"; fi
}
ship /tmp/records.tar.gz records.tar.gz
if [ -f /tmp/checkpoints.tar.gz ]; then
  used=$(( $(stat -c %s /tmp/records.tar.gz) + $(stat -c %s "$OUT/logs.tar.gz") ))
  size=$(stat -c %s /tmp/checkpoints.tar.gz)
  if (( used + size <= CKPT_MAX_MB * 1024 * 1024 )); then
    ship /tmp/checkpoints.tar.gz checkpoints.tar.gz
  else
    echo "checkpoints.tar.gz ($(( size / 1048576 )) MiB) does not fit beside the records in CKPT_MAX_MB=$CKPT_MAX_MB:" \
      "not returned; the checkpoints stay in $RUNS on this machine (RESUME=1 while it is warm)"
  fi
fi
ls -la "$OUT"
echo "total wall $(( $(date +%s) - start )) s"
grep -h "exit status\|wall\|Error\|error:" logs/*.log | tail -n 60
# The quality bar of every recording, from the manifests: in the call's printed output too, which comes back
# even when the files do not (a machine taken back during the fetch).
python benchmarks/summarize_records.py "$DATA" --runs "$RUNS" 2>&1 | tail -n 40

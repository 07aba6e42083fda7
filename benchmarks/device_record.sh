#!/usr/bin/env bash
# Behaviour agents + datasets on the GPU box, several tasks at once on one card (device tool).
#   OUT=/path TIME_LIMIT=480 bash benchmarks/device_record.sh HopperVelocityV1 HalfCheetahVelocityV1 ...
# Each task: benchmarks/record_all.py (PPO-Lagrangian, gpu preset, snapshots every 20 updates, or the
# overrides in PPO_ARGS, e.g. PPO_ARGS="--ppo num_updates=300 --ppo snapshot_every=10"; recording options
# for both passes in REC_ARGS, e.g. REC_ARGS="--episodes-per-snapshot 10"), in its own process with a share
# of the GPU memory; a task whose training hits TIME_LIMIT is recorded from the snapshots it has
# (--skip-train). Back in $OUT: <task>.tar.gz (snapshots, metrics, card, manifest, no HDF5: datasets
# regenerate from the snapshots with `python benchmarks/record_all.py --tasks T --skip-train`), and
# <task>.log; timings in the logs.
set -u
OUT=${OUT:-.}
TIME_LIMIT=${TIME_LIMIT:-480}
N=$#
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
for t in "$@"; do
  (
    start=$(date +%s)
    timeout "$TIME_LIMIT" python benchmarks/record_all.py --tasks "$t" --out "data/gpu/$t" \
      --runs runs/behaviour ${PPO_ARGS:---ppo snapshot_every=20} ${REC_ARGS:-}
    rc=$?  # 0: the quality bar passed, 1: it did not (the dataset is written either way), 124: cut off
    echo "[$t] record_all exit status $rc"
    if [[ $rc == 124 ]]; then
      python benchmarks/record_all.py --tasks "$t" --out "data/gpu/$t" --runs runs/behaviour --skip-train \
        --overwrite ${REC_ARGS:-}
    fi
    echo "[$t] wall $(( $(date +%s) - start )) s"
    tar czf "$OUT/$t.tar.gz" --exclude='*.hdf5' runs/behaviour/"$t" "data/gpu/$t"
  ) > "$OUT/$t.log" 2>&1 &
done
wait
nvidia-smi --query-gpu=name,memory.used --format=csv
tail -n 25 "$OUT"/*.log

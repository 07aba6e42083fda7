# Sourced by the device scripts: wait_for_jobs START DEADLINE PID... waits until every job has ended or
# DEADLINE seconds have passed since START (epoch seconds), then stops what still runs (the job and its
# children), so that a device call returns within its limit.
wait_for_jobs() {
  local start=$1 deadline=$2 p alive
  shift 2
  while (( $(date +%s) - start < deadline )); do
    alive=0
    for p in "$@"; do kill -0 "$p" 2>/dev/null && alive=1; done
    (( alive )) || break
    sleep 2
  done
  for p in "$@"; do
    if kill -0 "$p" 2>/dev/null; then
      echo "stopping job $p at the deadline ($deadline s)"
      pkill -TERM -P "$p"; kill -TERM "$p" 2>/dev/null
    fi
  done
}

# check_deadline SCRIPT DEADLINE refuses, before anything starts, a DEADLINE that is not a whole number of
# seconds or leaves less than PACK_MARGIN seconds (default 20) of the device tool's per-call limit CALL_LIMIT
# (default 600) for what runs after it: stopping the jobs and packing what comes back. A call that runs into
# the tool's limit returns only the files already written under $OUT (2026-12-24: device_record.sh with
# DEADLINE=592 brought back its logs and none of its snapshots).
check_deadline() {
  local script=$1 deadline=$2 limit=${CALL_LIMIT:-600} margin=${PACK_MARGIN:-20}
  if [[ ! $deadline =~ ^[0-9]+$ ]] || (( deadline > limit - margin )); then
    echo "$script: DEADLINE $deadline is not a whole number of seconds up to $(( limit - margin ))" \
         "(CALL_LIMIT $limit minus PACK_MARGIN $margin, the time the packing after the deadline needs)"
    exit 2
  fi
}

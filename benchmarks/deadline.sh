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

# Shared by the benchmark scripts (deploy/bench-ingest.sh, deploy/bench-service.sh); sourced
# after `set -euo pipefail` from the repo root. `bench_setup NAME` makes a work directory that
# is removed on exit with any learner still running, a fresh LEARNER_TOKEN, and finds SUMO.
bin=${BIN_DIR:-${CARGO_TARGET_DIR:-target}/release}
learner_pid=

bench_setup() {
  bench_name=$1
  work=$(mktemp -d "${TMPDIR:-/tmp}/$bench_name.XXXXXX")
  export LEARNER_TOKEN
  LEARNER_TOKEN=$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')
  trap bench_cleanup EXIT
  if [[ -z "${SUMO_HOME:-}" ]] && ! command -v sumo >/dev/null; then
    SUMO_HOME=$(ls -d "$PWD"/.venv/lib/python3*/site-packages/sumo 2>/dev/null | head -n1 || true)
    [[ -n "$SUMO_HOME" ]] || { echo "$bench_name: SUMO not found (make sumo)" >&2; exit 1; }
    export SUMO_HOME
  fi
}

bench_cleanup() {
  [[ -n "$learner_pid" ]] && kill "$learner_pid" 2>/dev/null && wait "$learner_pid" 2>/dev/null || true
  rm -rf "$work"
}

# The field $3 of the first JSON line of file $1 whose event is $2 (empty when there is none).
json_field() {
  python3 -c 'import json,sys
for l in open(sys.argv[1]):
    v = json.loads(l)
    if v.get("event") == sys.argv[2]:
        print(v[sys.argv[3]])
        break' "$1" "$2" "$3"
}

# Starts `learner serve-train --listen 127.0.0.1:0` with the arguments given; sets learner_pid,
# learner_url and metrics_addr (empty without --metrics).
start_learner() {
  local log=$work/learner-$RANDOM.log
  "$bin/learner" serve-train --listen 127.0.0.1:0 "$@" >"$log" 2>>"$work/learner.err" &
  learner_pid=$!
  for _ in $(seq 200); do
    grep -q '"listening"' "$log" 2>/dev/null && break
    sleep 0.05
  done
  learner_url=http://$(json_field "$log" listening addr)
  metrics_addr=$(json_field "$log" metrics addr)
}

stop_learner() {
  kill -TERM "$learner_pid" 2>/dev/null || true
  wait "$learner_pid" 2>/dev/null || true
  learner_pid=
}

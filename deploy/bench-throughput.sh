#!/usr/bin/env bash
# Env steps/s of 3 actors in containers (deploy/compose.yaml: learner and actors each in their
# own container, gRPC over a Docker network) against 3 actors as plain processes on this host
# (the launcher: learner and actors over loopback), with the same learner settings and episodes.
# Each setup runs DURATION seconds (default 90), then stops cleanly; one JSON line per setup:
# each actor's steps/s as it reports on stop (steps over its whole run, start-up included), their
# sum, and the learner's env steps/s from its last update line (steps received since it started).
# Needs the image (make image) and the release binaries.
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${DURATION:-90}
actors=3
horizon=900
rollouts=4
bin=${BIN_DIR:-${CARGO_TARGET_DIR:-target}/release}
image=${TRAFFIC_IMAGE:-dr-marl-traffic:latest}
work=$(mktemp -d "${TMPDIR:-/tmp}/bench-throughput.XXXXXX")
project="bench$$"
compose() {
  if docker compose version >/dev/null 2>&1; then docker compose "$@"; else docker-compose "$@"; fi
}
export LEARNER_TOKEN
LEARNER_TOKEN=$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')
cleanup() {
  compose -f deploy/compose.yaml -p "$project" down -v --timeout 30 >/dev/null 2>&1 || true
  rm -rf "$work"
}
trap cleanup EXIT

# Reads the lines on stdin; prints the JSON summary for setup $1.
summarize() {
  python3 -c '
import json, re, sys
setup, seconds = sys.argv[1], float(sys.argv[2])
actors, learner = [], None
for line in sys.stdin:
    start = line.find("{")
    if start < 0:
        continue
    try:
        v = json.loads(line[start:])
    except ValueError:
        continue
    if v.get("event") == "stopped" and "steps_per_s" in v:
        actors.append(round(v["steps_per_s"], 1))
    if v.get("event") == "update":
        learner = v["env_steps_per_s"]
if len(actors) != int(sys.argv[3]):
    sys.exit(f"bench-throughput: {setup}: {len(actors)} of {sys.argv[3]} actors reported steps/s (see the logs)")
print(json.dumps({"bench": "throughput", "setup": setup, "actors": len(actors), "seconds": seconds,
                  "actor_steps_per_s": actors, "sum_actor_steps_per_s": round(sum(actors), 1),
                  "learner_env_steps_per_s": None if learner is None else round(learner, 1)}))
' "$1" "$duration" "$actors"
}

# The actors as processes find SUMO through SUMO_HOME, PATH or the project's .venv.
if [[ -z "${SUMO_HOME:-}" ]] && ! command -v sumo >/dev/null; then
  SUMO_HOME=$(ls -d "$PWD"/.venv/lib/python3*/site-packages/sumo 2>/dev/null | head -n1 || true)
  [[ -n "$SUMO_HOME" ]] || { echo "bench-throughput: SUMO not found (make sumo)" >&2; exit 1; }
  export SUMO_HOME
fi

# 1. Processes: the launcher starts the learner and the actors on loopback.
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
"$bin/launcher" --actors "$actors" --horizon "$horizon" --rollouts "$rollouts" --listen "127.0.0.1:$port" \
  --checkpoint-dir "$work/checkpoints" --bin-dir "$bin" >"$work/processes.log" 2>"$work/processes.err" &
launcher=$!
sleep "$duration"
kill -TERM "$launcher"
wait "$launcher" || true
summarize processes <"$work/processes.log" || { tail -20 "$work/processes.err" >&2; exit 1; }

# 2. Containers: the same through the compose file.
TRAFFIC_IMAGE=$image LEARNER_PUBLISH=127.0.0.1: LEARNER_ROLLOUTS=$rollouts ACTOR_HORIZON=$horizon \
  compose -f deploy/compose.yaml -p "$project" up -d --scale actor="$actors" >/dev/null 2>&1
sleep "$duration"
compose -f deploy/compose.yaml -p "$project" stop --timeout 60 >/dev/null 2>&1
compose -f deploy/compose.yaml -p "$project" logs --no-color 2>/dev/null | summarize containers

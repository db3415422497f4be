#!/usr/bin/env bash
# End to end: env steps/s through the whole service against the same actor alone, with the same
# policy, seeds and episodes, so only the service differs. The policy is a fresh learner's
# version-0 checkpoint. "alone" runs it with `train-worker --frozen-policy` (SUMO, observations,
# sampled actions; nothing streamed). "grpc" and "shm" run the same actor against a learner
# resumed from that checkpoint with `--ingest-only` (it takes, validates and assembles every chunk
# and drops full batches, so the policy, and so the traffic, stays the same as alone), chunks
# over forced gRPC or forced shared memory. "2 actors" runs two such actors at once (seeds 1, 2;
# shared memory), against each seed alone over shared memory. REPEATS (default 3) rounds,
# interleaved; EPISODES (default 6) of 900 s each. One JSON line per run (the actors' own
# `stopped` lines: steps over their whole run), then one summary line with the medians, the
# service overhead and the 2-actor speed-up (their sum over the mean of the two seeds alone).
# Needs the release binaries.
set -euo pipefail
cd "$(dirname "$0")/.."
source deploy/bench-lib.sh
repeats=${REPEATS:-3}
episodes=${EPISODES:-6}
bench_setup bench-service

# One actor; prints its `stopped` line tagged with the setup.
actor() {
  local setup=$1 seed=$2
  shift 2
  "$bin/actor" --config configs/actor.toml train-worker --horizon 900 --episodes "$episodes" \
    --seed "$seed" --actor-id "bench-$setup-$seed" "$@" 2>>"$work/actor.err" |
    python3 -c 'import json,sys
for l in sys.stdin:
    v = json.loads(l)
    if v.get("event") == "stopped":
        print(json.dumps({"bench": "service", "setup": sys.argv[1], "seed": int(sys.argv[2]),
                          "steps": v["steps"], "steps_per_s": round(v["steps_per_s"], 1)}))' "$setup" "$seed"
}

start_learner --config configs/learner.toml --checkpoint-dir "$work/policy"
stop_learner
[[ -s "$work/policy/LATEST" ]] || { echo "bench-service: no version-0 checkpoint" >&2; exit 1; }

lines=$work/lines.jsonl
for _ in $(seq "$repeats"); do
  actor alone 1 --frozen-policy "$work/policy" | tee -a "$lines"
  for transport in grpc shm; do
    start_learner --resume "$work/policy" --ingest-only --transport "$transport"
    actor "$transport" 1 --learner "$learner_url" --transport "$transport" | tee -a "$lines"
    stop_learner
  done
  # Seed 2 alone too: the two actors below run different traffic (seeds 1 and 2).
  start_learner --resume "$work/policy" --ingest-only --transport shm
  actor shm 2 --learner "$learner_url" --transport shm | tee -a "$lines"
  stop_learner
  start_learner --resume "$work/policy" --ingest-only --transport shm
  actor "2actors" 1 --learner "$learner_url" --transport shm | tee -a "$lines" &
  first=$!
  actor "2actors" 2 --learner "$learner_url" --transport shm | tee -a "$lines"
  wait "$first"
  stop_learner
done

python3 -c '
import json, statistics, sys
runs = [json.loads(l) for l in open(sys.argv[1])]
def med(setup, seed=1):
    xs = [r["steps_per_s"] for r in runs if r["setup"] == setup and r["seed"] == seed]
    return round(statistics.median(xs), 1) if xs else None
alone, grpc, shm, shm2 = med("alone"), med("grpc"), med("shm"), med("shm", 2)
two_1, two_2 = med("2actors", 1), med("2actors", 2)
two_sum = round(two_1 + two_2, 1) if two_1 and two_2 else None
# The speed-up: both actors together against each seed alone, averaged.
one = (shm + shm2) / 2 if shm and shm2 else None
print(json.dumps({"bench": "service", "summary": True, "alone_steps_per_s": alone,
    "grpc_steps_per_s": grpc, "shm_steps_per_s": shm,
    "grpc_overhead": round(1 - grpc / alone, 3), "shm_overhead": round(1 - shm / alone, 3),
    "shm_seed2_steps_per_s": shm2, "two_actors_steps_per_s": [two_1, two_2],
    "two_actors_sum_steps_per_s": two_sum,
    "two_over_one": round(two_sum / one, 2) if two_sum and one else None}))
' "$lines"

#!/usr/bin/env bash
# Learner ingest: how many actors one learner keeps up with. One real actor (real SUMO) first
# records two 900 s episodes as they go over the wire (`actor train-worker --record`); then, for
# each count in RUNS (default "1 2 4 8 16 32") and each learner in LEARNERS (default "ppo
# ingest-only"), a fresh learner takes `actor replay --runs N`: N synthetic actors, each on its
# own gRPC connection, pushing the recording as fast as the learner's flow control lets them, for
# SECONDS_PER_RUN (default 30). `ppo` is the real learner (configs/learner.toml: a PPO update on
# every 10 episodes); `ingest-only` drops each full batch untrained, which isolates the gRPC
# ingest (decode, validation, assembly) from the PPO compute. One JSON line per run: env steps/s
# the learner took, the share of the synthetic actors' time spent waiting on the learner (near 1:
# the learner is the bottleneck), the env steps/s it trained on (the rest went stale waiting and
# was dropped), the PPO updates done and their mean wall time, and how many real actors that
# rate would feed at the recording actor's own env steps/s.
# MODES (default "before after") compares the learner as it was before issue 17 with today's:
# `before` trains with burn's autodiff on one thread (`ppo.gradients = "autodiff"`), admits
# every episode (`service.admission = false`) and the synthetic actors push without asking
# (`actor replay --no-admission`); `after` is the shipped default (manual gradients on every
# core, admission on).
# Needs the release binaries.
set -euo pipefail
cd "$(dirname "$0")/.."
source deploy/bench-lib.sh
runs_list=${RUNS:-"1 2 4 8 16 32"}
learners=${LEARNERS:-"ppo ingest-only"}
modes=${MODES:-"before after"}
seconds=${SECONDS_PER_RUN:-30}
bench_setup bench-ingest
recording=${RECORDING:-$work/chunks.bin}
learner_args=(--config configs/learner.toml --transport grpc --checkpoint-every 0 --metrics 127.0.0.1:0)

# The recording, and the recording actor's own env steps/s (its `stopped` line).
actor_steps_per_s=null
if [[ ! -s "$recording" ]]; then
  start_learner "${learner_args[@]}"
  "$bin/actor" --config configs/actor.toml train-worker --learner "$learner_url" --transport grpc \
    --horizon 900 --episodes 2 --seed 7 --actor-id recorder --record "$recording" >"$work/recorder.log"
  stop_learner
  actor_steps_per_s=$(json_field "$work/recorder.log" stopped steps_per_s)
fi

# The `before` learner: configs/learner.toml with the old gradient engine and no admission.
before_config=$work/learner-before.toml
sed 's/^\[ppo\]$/[ppo]\ngradients = "autodiff"/' configs/learner.toml >"$before_config"
printf '\n[service]\nadmission = false\n' >>"$before_config"

for mode in $modes; do
for learner in $learners; do
for runs in $runs_list; do
  extra=()
  replay_extra=()
  [[ "$learner" == ingest-only ]] && extra=(--ingest-only)
  args=("${learner_args[@]}")
  if [[ "$mode" == before ]]; then
    args=(--config "$before_config" "${learner_args[@]:2}")
    replay_extra=(--no-admission)
  fi
  start_learner "${args[@]}" "${extra[@]}"
  replay=$("$bin/actor" replay --learner "$learner_url" --chunks "$recording" --runs "$runs" --seconds "$seconds" "${replay_extra[@]}")
  page=$(python3 -c 'import socket,sys
host, port = sys.argv[1].rsplit(":", 1)
s = socket.create_connection((host, int(port)), timeout=5)
s.sendall(b"GET /metrics HTTP/1.1\r\nHost: bench\r\n\r\n")
data = b""
while chunk := s.recv(65536):
    data += chunk
print(data.decode().split("\r\n\r\n", 1)[1])' "$metrics_addr")
  stop_learner
  python3 -c '
import json, sys
replay, page, actor_rate, learner, mode = json.loads(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5]
metrics = {}
for line in page.splitlines():
    if line and not line.startswith("#"):
        name, value = line.rsplit(" ", 1)
        metrics[name] = float(value)
updates = metrics.get("learner_update_seconds_count", 0.0)
rate = replay["env_steps_per_s"]
# Every trained agent-step is one observation of the policy-lag histogram.
trained = metrics.get("learner_policy_lag_count", 0.0) / replay["num_agents"]
stale = int(metrics.get("learner_dropped_stale_samples_total", 0))
taken = int(metrics.get("learner_env_steps_total", 0)) * replay["num_agents"]
out = {"bench": "ingest", "mode": mode, "learner": learner, "runs": replay["runs"], "seconds": round(replay["wall_s"], 1),
       "env_steps_per_s": round(rate, 1), "trained_env_steps_per_s": round(trained / replay["wall_s"], 1),
       "mib_per_s": round(replay["mib_per_s"], 1),
       "blocked_share": round(replay["blocked_share"], 3), "admission_share": round(replay["admission_share"], 3),
       "failed_streams": replay["failed_streams"],
       "abandoned_streams": replay["abandoned_streams"],
       "ppo_updates": int(updates), "batches_dropped": int(metrics.get("learner_batches_dropped_total", 0)),
       "mean_update_s": round(metrics["learner_update_seconds_sum"] / updates, 3) if updates else None,
       "learner_env_steps_total": int(metrics.get("learner_env_steps_total", 0)),
       "stale_samples_dropped": stale, "stale_share": round(stale / taken, 4) if taken else None}
if actor_rate != "null":
    out["recording_actor_steps_per_s"] = round(float(actor_rate), 1)
    out["real_actors_fed"] = round((trained / replay["wall_s"] if learner == "ppo" else rate) / float(actor_rate), 1)
print(json.dumps(out))
' "$replay" "$page" "$actor_steps_per_s" "$learner" "$mode"
done
done
done

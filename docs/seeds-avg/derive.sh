#!/usr/bin/env bash
# docs/seeds-avg/derive.sh [SEEDS]: issue 32's tail averaging on the same trained runs as
# docs/seeds-held/before. Copies before/seed-<s>'s clone, baseline and estimator stages (never
# retrained) into seed-<s> and runs the pipeline there with after.toml: it fine-tunes DR-MARL
# under the frozen CB-WCE, averages the last four checkpoints, blends the average and evaluates
# it as `dr-marl`, with the blend of the last checkpoint alone (the rule before) as
# `dr-marl-last` and the average unblended as `dr-marl-tuned`. Every other controller is
# evaluated again (the evaluation records are not kept in git), except the clone (below).
# Run `derive.sh 1` first: seeds 2 and 3 then reuse its classical records.
# LAUNCHER (default target/release/launcher) runs it.
set -euo pipefail
seeds=${1:-1,2,3}
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
launcher=${LAUNCHER:-$root/target/release/launcher}
for s in ${seeds//,/ }; do
    from=$root/docs/seeds-held/before/seed-$s
    to=$here/seed-$s
    [ -f "$to/report.md" ] && continue
    [ -f "$from/report.md" ] || { echo "derive.sh: $from has no report.md" >&2; exit 1; }
    mkdir -p "$to/evaluation"
    for stage in clone baseline estimator; do
        [ -d "$to/$stage" ] || cp -a "$from/$stage" "$to/$stage"
    done
    # The clone's weights are not kept in git, so its records come from before's results.csv,
    # each rollout's series reduced to its horizon mean (mp-clone is in no comparison here).
    [ -f "$to/evaluation/mp-clone-group-0.jsonl" ] || python3 - "$from/results.csv" "$to/evaluation" <<'PY'
import csv, json, sys
ints = {"group", "rollout", "seed", "seconds", "policy_version", "throughput", "inserted", "teleports",
        "backlog", "collisions"}
floats = {"mean_queue", "mean_speed", "mean_travel_time_s", "total_waiting_s", "mean_backlog"}
out = {}
for row in csv.DictReader(open(sys.argv[1])):
    if row["controller"] != "mp-clone":
        continue
    r = {"controller": row["controller"]}
    for k, v in row.items():
        if k in ints:
            r[k] = int(v) if v != "" else None
        elif k in floats:
            r[k] = float(v)
        elif k == "junction_collisions_checked":
            r[k] = v == "true"
    r.update(wall_s=0.0, series_every_s=r["seconds"], queue_series=[r["mean_queue"]], speed_series=[r["mean_speed"]])
    out.setdefault(r["group"], []).append(r)
for g, rows in out.items():
    rows.sort(key=lambda r: r["rollout"])
    with open(f"{sys.argv[2]}/mp-clone-group-{g}.jsonl", "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)
PY
    # The classical controllers are deterministic on the evaluation seeds: seed 1's records
    # serve every seed once they exist.
    if [ "$s" != 1 ] && [ -f "$here/seed-1/report.md" ]; then
        for c in fixed-time webster max-pressure; do
            cp -n "$here/seed-1/evaluation/$c"-group-*.jsonl "$to/evaluation/"
        done
    fi
done
exec "$launcher" pipeline --config "$here/after.toml" --out "$here" --seeds "$seeds"

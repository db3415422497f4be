#!/bin/bash
# What the TensorBoard writer costs: the grid's training through the real service (the plain
# launcher: a learner and 2 actors, 30 updates), run PAIRS times with the writer and without it
# (--no-tensorboard), alternating, then one JSON line per arm and one for the paired differences.
# Usage, from a built checkout: docs/tensorboard/ab.sh [PAIRS] [DIR]
set -euo pipefail
cd "$(dirname "$0")/../.."
pairs=${1:-5}
out=${2:-/tmp/tensorboard-ab}
rm -rf "$out"
for i in $(seq 1 "$pairs"); do
  for arm in on off; do
    d=$out/$arm$i
    mkdir -p "$d"
    if [ $arm = on ]; then tb=(--tensorboard "$d/tb"); else tb=(--no-tensorboard); fi
    ./target/release/launcher --updates 30 --log-dir "$d" --checkpoint-dir "$d/checkpoints" "${tb[@]}" > "$d/launcher.log" 2>&1
  done
done
python3 docs/tensorboard/ab_summary.py "$out" "$pairs"

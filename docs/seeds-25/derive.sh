#!/usr/bin/env bash
# docs/seeds-25/derive.sh [SEEDS]: the rule from before this change on the same trained runs.
# Copies after/seed-<s>'s trained stages (clone, baseline, estimator, DR-MARL fine-tuning; never
# retrained) into before/seed-<s>, with configs/quick.toml as it was at 8b5d595 (blend = 0.5),
# and runs the pipeline there: it builds the 0.5 blend of the same last checkpoint and evaluates
# it. The evaluation records of every other controller are copied (the same policies on the same
# seeds give the same records). LAUNCHER (default target/release/launcher) runs it.
set -euo pipefail
seeds=${1:-1,2,3}
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
launcher=${LAUNCHER:-$root/target/release/launcher}
config=$here/before.toml
{
    echo "# docs/seeds-25/derive.sh: configs/quick.toml at 8b5d595 (blend = 0.5), the rule before the change"
    git -C "$root" show 8b5d595:configs/quick.toml
} > "$config"
for s in ${seeds//,/ }; do
    from=$here/after/seed-$s
    to=$here/before/seed-$s
    [ -f "$to/report.md" ] && continue
    [ -f "$from/report.md" ] || { echo "derive.sh: $from has no report.md yet" >&2; exit 1; }
    mkdir -p "$to/evaluation"
    for stage in clone baseline estimator dr-marl; do
        [ -d "$to/$stage" ] || cp -a "$from/$stage" "$to/$stage"
    done
    rm -rf "$to/dr-marl/blend"
    (cd "$from/evaluation" && find . -type f ! -name 'dr-marl-group-*' ! -path './logs/*' -print0) |
        (cd "$from/evaluation" && xargs -0 -r cp --parents -n -t "$to/evaluation")
done
exec "$launcher" pipeline --config "$config" --out "$here/before" --seeds "$seeds"

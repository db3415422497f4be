#!/usr/bin/env bash
# docs/seeds-held/derive.sh [SEEDS]: issue 32's held episodes on the same trained runs as before/.
# Copies before/seed-<s>'s clone, baseline and estimator stages (never retrained) into
# after/seed-<s>, with every evaluation record of a controller that does not depend on the
# DR-MARL stage (the same policies on the same seeds give the same records), and runs the
# pipeline there with after.toml: it fine-tunes DR-MARL under held episodes and the frozen
# CB-WCE, blends it and evaluates it. So before/ and after/ differ in the DR-MARL stage alone.
# LAUNCHER (default target/release/launcher) runs it.
set -euo pipefail
seeds=${1:-1,2,3}
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
launcher=${LAUNCHER:-$root/target/release/launcher}
for s in ${seeds//,/ }; do
    from=$here/before/seed-$s
    to=$here/after/seed-$s
    [ -f "$to/report.md" ] && continue
    [ -f "$from/report.md" ] || { echo "derive.sh: $from has no report.md yet" >&2; exit 1; }
    mkdir -p "$to/evaluation"
    for stage in clone baseline estimator; do
        [ -d "$to/$stage" ] || cp -a "$from/$stage" "$to/$stage"
    done
    (cd "$from/evaluation" && find . -type f ! -name 'dr-marl-*' ! -path './logs/*' -print0) |
        (cd "$from/evaluation" && xargs -0 -r cp --parents -n -t "$to/evaluation")
done
exec "$launcher" pipeline --config "$here/after.toml" --out "$here/after" --seeds "$seeds"

#!/usr/bin/env bash
# docs/seeds-blends/derive.sh VARIANT [SEEDS]: evaluates the trained stages of after/seed-<s>
# (baseline, clone, estimator, DR-MARL fine-tuning) under another rule for the evaluated DR-MARL,
# into VARIANT/seed-<s>, so that the rules are compared on the same trained policies:
#   before  configs/quick.toml without [dr_marl.selection]: `dr-marl` is the 0.5 blend of the
#           last checkpoint (the rule up to 5faf314);
#   v1      configs/quick.toml with session 20's candidates (every checkpoint as it is, and the
#           last one's blend).
# Every evaluation record but `dr-marl`'s is copied (the other controllers are the same
# policies on the same seeds); the pipeline then runs what the variant's rule needs.
# LAUNCHER (default target/release/launcher) runs it.
set -euo pipefail
variant=$1
seeds=${2:-1,2,3}
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
launcher=${LAUNCHER:-$root/target/release/launcher}
config=$here/$variant.toml
python3 - "$root/configs/quick.toml" "$variant" "$config" <<'PY'
import re, sys
src, variant, out = sys.argv[1:]
text = open(src).read()
if variant == "before":
    text, n = re.subn(r"\n\[dr_marl\.selection\]\n(?:[^\[\n][^\n]*\n)*", "\n", text)
elif variant == "v1":
    text, n = re.subn(r'\ncandidates = "blends"\n', "\n", text)
else:
    sys.exit(f"unknown variant {variant}: before or v1")
if n != 1:
    sys.exit(f"configs/quick.toml: the {variant} edit matched {n} times")
open(out, "w").write(f"# derive.sh {variant}: configs/quick.toml, edited\n" + text)
PY
for s in ${seeds//,/ }; do
    from=$here/after/seed-$s
    to=$here/$variant/seed-$s
    [ -f "$to/report.md" ] && continue
    [ -f "$from/report.md" ] || { echo "derive.sh: $from has no report.md yet" >&2; exit 1; }
    mkdir -p "$to/evaluation"
    for stage in clone baseline estimator dr-marl; do
        [ -d "$to/$stage" ] || cp -a "$from/$stage" "$to/$stage"
    done
    rm -rf "$to/dr-marl/blends"
    (cd "$from/evaluation" && find . -type f ! -name 'dr-marl-group-*' ! -path './logs/*' -print0) |
        (cd "$from/evaluation" && xargs -0 cp --parents -n -t "$to/evaluation")
done
exec "$launcher" pipeline --config "$config" --out "$here/$variant" --seeds "$seeds"

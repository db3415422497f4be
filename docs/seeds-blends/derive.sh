#!/usr/bin/env bash
# docs/seeds-blends/derive.sh VARIANT [SEEDS]: evaluates trained stages again under another rule
# or measurement, into VARIANT/seed-<s>, so that the variants are compared on the same trained
# policies (baseline, clone, estimator and DR-MARL fine-tuning copied, never retrained):
#   before     from after/: after's config without [dr_marl.selection], so `dr-marl` is the
#              0.5 blend of the last checkpoint (the rule up to 5faf314);
#   v1         from after/: session 20's candidates (every checkpoint as it is, and the last
#              one's blend);
#   after-35   from after/: the same rule, with 35 evaluation rollouts on group 6 as on group 1;
#   before-35  from before/: likewise.
# The evaluation records the variant shares with its source are copied (the same policies on
# the same seeds give the same records); the pipeline runs the rest. LAUNCHER (default
# target/release/launcher) runs it.
set -euo pipefail
variant=$1
seeds=${2:-1,2,3}
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
launcher=${LAUNCHER:-$root/target/release/launcher}
case $variant in
    before | v1) source=after; drop='dr-marl-group-*'; stages='clone baseline estimator dr-marl' ;;
    after-35) source=after; drop='*-group-6*'; stages='clone baseline estimator dr-marl selection' ;;
    before-35) source=before; drop='*-group-6*'; stages='clone baseline estimator dr-marl' ;;
    *) echo "derive.sh: unknown variant $variant (before, v1, after-35, before-35)" >&2; exit 2 ;;
esac
config=$here/$variant.toml
# after/ ran configs/quick.toml as of commit 41af8f5 (with [dr_marl.selection], candidates = "blends").
git -C "$root" show 41af8f5:configs/quick.toml > "$config.src"
python3 - "$config.src" "$variant" "$config" <<'PY'
import os, re, sys
src, variant, out = sys.argv[1:]
text = open(src).read()
os.remove(src)
def edit(text, pattern, replacement, what):
    text, n = re.subn(pattern, replacement, text)
    if n != 1:
        sys.exit(f"configs/quick.toml: {what} matched {n} times")
    return text
if variant.startswith("before"):
    text = edit(text, r"\n\[dr_marl\.selection\]\n(?:[^\[\n][^\n]*\n)*", "\n", "[dr_marl.selection]")
if variant == "v1":
    text = edit(text, r'\ncandidates = "blends"\n', "\n", "candidates")
if variant.endswith("-35"):
    text = edit(text, r"\nrollouts_of_group = \{ 1 = 35 \}\n", "\nrollouts_of_group = { 1 = 35, 6 = 35 }\n", "rollouts_of_group")
open(out, "w").write(f"# derive.sh {variant}: configs/quick.toml of 41af8f5, edited\n" + text)
PY
for s in ${seeds//,/ }; do
    from=$here/$source/seed-$s
    to=$here/$variant/seed-$s
    [ -f "$to/report.md" ] && continue
    [ -f "$from/report.md" ] || { echo "derive.sh: $from has no report.md yet" >&2; exit 1; }
    mkdir -p "$to/evaluation"
    for stage in $stages; do
        [ -d "$to/$stage" ] || cp -a "$from/$stage" "$to/$stage"
    done
    case $variant in
        before | v1) rm -rf "$to/dr-marl/blends" ;;
        # The chosen policy is the copy's.
        *) [ ! -f "$to/selection/chosen.json" ] || sed -i "s#seeds-blends/$source/seed-#seeds-blends/$variant/seed-#" "$to/selection/chosen.json" ;;
    esac
    (cd "$from/evaluation" && find . -type f ! -name "$drop" ! -path './logs/*' -print0) |
        (cd "$from/evaluation" && xargs -0 -r cp --parents -n -t "$to/evaluation")
done
exec "$launcher" pipeline --config "$config" --out "$here/$variant" --seeds "$seeds"

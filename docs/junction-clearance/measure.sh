#!/bin/sh
# Re-evaluates the controllers of docs/resco-backlog on group 0 and the four evaluation groups
# with the clearance held while the junction is occupied (`--clearance-extension EXT`), the same
# SUMO seeds 1..10, into docs/junction-clearance/runs/ext<EXT>/. Resumes per file. The learned
# policies are docs/resco-backlog's, trained without the extension.
#
#     docs/junction-clearance/measure.sh 10 cologne1 cologne3
set -eu
ext=$1
shift
here=docs/junction-clearance
trained=docs/resco-backlog/train
seeds=1,2,3,4,5,6,7,8,9,10
mkdir -p "$here/runs/ext$ext"
for s in "$@"; do
    g="$here/groups/$s"
    if [ ! -f "$g/groups.toml" ]; then
        actor network derive --resco "$s" --spec configs/network/groups.toml --out "$g" > /dev/null
    fi
    for group in g0-original $(sed -n 's/^name = "\(e[0-9][^"]*\)"/\1/p' "$g/groups.toml"); do
        for c in max-pressure greedy marl dr-marl; do
            if [ "$group" = g0-original ]; then
                f="$here/runs/ext$ext/$s.$c.jsonl"
                routes=""
            else
                f="$here/runs/ext$ext/$s.$c@$group.jsonl"
                routes="--routes $g/$group.rou.xml"
            fi
            [ -f "$f" ] && [ "$(grep -c . "$f")" -eq 10 ] && continue
            case $c in
                marl) who="--policy $trained/$s.marl/checkpoints" ;;
                dr-marl) who="--policy $trained/$s.dr-marl/blend" ;;
                *) who="--controller $c" ;;
            esac
            # shellcheck disable=SC2086
            actor network evaluate --resco "$s" $routes $who --seeds $seeds --clearance-extension "$ext" \
                2> "$f.log" | grep '^{' > "$f.tmp"
            mv "$f.tmp" "$f"
            rm -f "$f.log"
        done
    done
done

#!/usr/bin/env python3
"""The clearance held while the junction is occupied, against the fixed clearance.

Arm `fixed`: docs/resco-backlog/results.csv (RESCO's clearance: the yellow, no all-red).
Arm `held`: docs/junction-clearance/runs/ext<EXT>/*.jsonl (`measure.sh EXT`): the same
controllers (the learned ones are the same weights), groups and SUMO seeds, with
`--clearance-extension EXT`. fixed-time runs the net's own programs in both (one record set).

Per scenario and controller, over the evaluation groups: J_worst of RESCO's delay in each arm
and held − fixed with a paired, stratified bootstrap (seeds resampled within each group, one
draw for both arms; 2000 draws, 2.5–97.5 %); the gridlocked rollouts out of 40 (more than a
quarter of the rollout's vehicles never inserted: the net has stopped; an oversaturated entry
leaves 100–250 of cologne3's 2000–2800 outside and keeps moving); group 0's mean delay in each arm and the paired difference
(mean ± 95 % t). Then, in the held arm: DR-MARL − MARL and DR-MARL − the best classical
controller (fixed-time's records from docs/resco-backlog), with the same bootstrap.

Usage: python3 docs/junction-clearance/compare.py EXT [SCENARIO,...]
       python3 docs/junction-clearance/compare.py RESULTS.csv [SCENARIO,...]
The second form takes the held arm from a benchmark run under `--clearance-extension`
(docs/resco-clearance/results.csv: its policies trained under the held clearance too). A
scenario the fixed arm has no rollouts of (grid4x4, arterial4x4, ingolstadt21 in
docs/resco-backlog) reads "not run" in the first table.
"""

import csv
import json
import math
import random
import statistics
import sys
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
FIXED = HERE.parent / "resco-backlog" / "results.csv"
CONTROLLERS = ("max-pressure", "greedy", "marl", "dr-marl")
CLASSICAL = ("fixed-time", "max-pressure", "greedy")
DRAWS = 2000
GRIDLOCK = 0.25
T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
        2.060, 2.056, 2.052, 2.048, 2.045]


def load_fixed():
    return load_fixed_from(FIXED)


def load_fixed_from(path):
    rows, sets = defaultdict(dict), {}
    with open(path, newline="") as f:
        for line, r in enumerate(csv.DictReader(f), start=2):
            try:
                rows[(r["scenario"], r["controller"], r["group"])][int(r["seed"])] = r
                sets[(r["scenario"], r["group"])] = r["set"]
            except (KeyError, ValueError) as e:
                sys.exit(f"{path}:{line}: {e}")
    return rows, sets


def load_held(ext):
    rows = defaultdict(dict)
    for path in sorted((HERE / "runs" / f"ext{ext}").glob("*.jsonl")):
        stem = path.name[: -len(".jsonl")]
        head, _, group = stem.partition("@")
        scenario, _, controller = head.partition(".")
        for line, text in enumerate(path.read_text().splitlines(), start=1):
            try:
                r = json.loads(text)
            except json.JSONDecodeError as e:
                sys.exit(f"{path}:{line}: {e}")
            rows[(scenario, controller, group or "g0-original")][int(r["seed"])] = r
    return rows


def mean_ci(diffs):
    m = statistics.fmean(diffs)
    t = T975[min(len(diffs), 30) - 2]
    return m, t * statistics.stdev(diffs) / math.sqrt(len(diffs))


def worst(groups, side):
    return max(statistics.fmean(p[side] for p in pairs) for pairs in groups)


def paired_worst(a_rows, b_rows, groups):
    """J_worst of a and b over `groups`, and the bootstrap interval of b − a."""
    paired = []
    for a, b in zip(a_rows, b_rows):
        seeds = sorted(set(a) & set(b))
        paired.append([(float(a[k]["delay_s"]), float(b[k]["delay_s"])) for k in seeds])
    wa, wb = worst(paired, 0), worst(paired, 1)
    rng = random.Random(30)
    boot = []
    for _ in range(DRAWS):
        drawn = [[p[rng.randrange(len(p))] for _ in p] for p in paired]
        boot.append(worst(drawn, 1) - worst(drawn, 0))
    boot.sort()
    return wa, wb, boot[int(0.025 * DRAWS)], boot[int(0.975 * DRAWS) - 1]


def gridlocked(rows):
    return sum(1 for g in rows for r in g.values()
               if float(r["never_inserted"]) > GRIDLOCK * float(r["vehicles"]))


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    ext = sys.argv[1]
    fixed, sets = load_fixed()
    if ext.endswith(".csv"):
        path = Path(ext)
        ext = json.loads((path.parent / "timing.json").read_text())["clearance_extension_s"]
        held, held_sets = load_fixed_from(path)
        # A scenario the fixed arm never evaluated still has its groups in the held one.
        sets = {**held_sets, **sets}
    else:
        held = load_held(ext)
    scenarios = sys.argv[2].split(",") if len(sys.argv) > 2 else sorted({k[0] for k in held})
    print(f"Held clearance (at most {ext} s more) against the fixed one, J_worst of delay (s) over "
          "the evaluation groups:\n")
    print("| scenario | controller | J_worst: fixed | held | held − fixed [95 %] | gridlocked of 40: "
          "fixed | held | group 0: fixed | held | held − fixed |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    summary = []
    for s in scenarios:
        evaluation = sorted(g for (sc, g), st in sets.items() if sc == s and st == "evaluation")
        for c in CONTROLLERS:
            if not all((s, c, g) in held for g in evaluation + ["g0-original"]):
                continue
            if not all((s, c, g) in fixed for g in evaluation + ["g0-original"]):
                print(f"| {s} | {c} | not run | | | | | | | |")
                continue
            a = [fixed[(s, c, g)] for g in evaluation]
            b = [held[(s, c, g)] for g in evaluation]
            wa, wb, lo, hi = paired_worst(a, b, evaluation)
            a0, b0 = fixed[(s, c, "g0-original")], held[(s, c, "g0-original")]
            seeds0 = sorted(set(a0) & set(b0))
            m0a = statistics.fmean(float(a0[k]["delay_s"]) for k in seeds0)
            m0b = statistics.fmean(float(b0[k]["delay_s"]) for k in seeds0)
            d, h = mean_ci([float(b0[k]["delay_s"]) - float(a0[k]["delay_s"]) for k in seeds0])
            print(f"| {s} | {c} | {wa:.2f} | {wb:.2f} | {wb - wa:+.2f} [{lo:+.2f}, {hi:+.2f}] "
                  f"| {gridlocked(a)} | {gridlocked(b)} | {m0a:.2f} | {m0b:.2f} | {d:+.2f} ± {h:.2f} |")
        if all((s, c, g) in held for c in ("marl", "dr-marl") for g in evaluation + ["g0-original"]):
            summary.append((s, evaluation))
    if not summary:
        return
    print("\nIn the held arm: DR-MARL against MARL and against the best classical controller "
          "(fixed-time unchanged: the net's programs):\n")
    print("| scenario | fixed-time | max-pressure | greedy | marl | dr-marl | DR-MARL − MARL [95 %] "
          "| DR-MARL − best classical [95 %] | group 0: DR-MARL − MARL |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for s, evaluation in summary:
        # fixed-time runs the net's programs in both arms: the held folder's copy, else the fixed one's.
        arm = lambda c: [(held if c != "fixed-time" or (s, c, g) in held else fixed)[(s, c, g)]
                         for g in evaluation]
        if not all((s, c, g) in held for c in ("max-pressure", "greedy") for g in evaluation):
            continue
        js = {c: worst([[(0.0, float(r["delay_s"])) for r in g.values()] for g in arm(c)], 1)
              for c in CLASSICAL + ("marl", "dr-marl")}
        best = min(CLASSICAL, key=lambda c: js[c])
        _, _, lo, hi = paired_worst(arm("marl"), arm("dr-marl"), evaluation)
        _, _, blo, bhi = paired_worst(arm(best), arm("dr-marl"), evaluation)
        m0, d0 = held[(s, "marl", "g0-original")], held[(s, "dr-marl", "g0-original")]
        seeds0 = sorted(set(m0) & set(d0))
        d, h = mean_ci([float(d0[k]["delay_s"]) - float(m0[k]["delay_s"]) for k in seeds0])
        print(f"| {s} | " + " | ".join(f"{js[c]:.2f}" for c in CLASSICAL + ("marl", "dr-marl"))
              + f" | {js['dr-marl'] - js['marl']:+.2f} [{lo:+.2f}, {hi:+.2f}] "
              f"| {js['dr-marl'] - js[best]:+.2f} [{blo:+.2f}, {bhi:+.2f}] ({best}) | {d:+.2f} ± {h:.2f} |")


if __name__ == "__main__":
    main()

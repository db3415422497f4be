#!/usr/bin/env python3
"""The learned controllers with the entry backlog in their reward against docs/resco-shift's.

Reads docs/resco-backlog/results.csv and docs/resco-shift/results.csv (the same groups, the same
SUMO seeds, the same classical records) and prints, per scenario and learned controller:
- J_worst of RESCO's delay over the evaluation groups in each arm, and the difference
  backlog − shift with a paired, stratified bootstrap interval (seeds resampled within each
  group, the same draw for both arms; 2000 draws, 2.5–97.5 %);
- group 0's mean delay in each arm, and the difference's mean ± 95 % t over paired seeds;
- the mean vehicles never inserted per rollout, over all 12 groups, in each arm.

Usage: python3 docs/resco-backlog/compare.py [SCENARIO,...]
"""

import csv
import math
import random
import statistics
import sys
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
ARMS = {"shift": HERE.parent / "resco-shift" / "results.csv", "backlog": HERE / "results.csv"}
LEARNED = ("marl", "dr-marl")
DRAWS = 2000
# Two-sided 97.5 % quantiles of Student's t for n − 1 degrees of freedom, n = 2..30.
T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
        2.060, 2.056, 2.052, 2.048, 2.045]


def load(path):
    """(scenario, controller, group) -> {seed: row}, and group -> set."""
    rows = defaultdict(dict)
    sets = {}
    with open(path, newline="") as f:
        for line, r in enumerate(csv.DictReader(f), start=2):
            try:
                key = (r["scenario"], r["controller"], r["group"])
                rows[key][int(r["seed"])] = r
                sets[(r["scenario"], r["group"])] = r["set"]
            except (KeyError, ValueError) as e:
                sys.exit(f"{path}:{line}: {e}")
    return rows, sets


def mean_ci(diffs):
    m = statistics.fmean(diffs)
    if len(diffs) < 2:
        return m, float("nan")
    t = T975[min(len(diffs), 30) - 2]
    return m, t * statistics.stdev(diffs) / math.sqrt(len(diffs))


def worst(groups, pick):
    return max(statistics.fmean(pick(pairs)) for pairs in groups)


def main():
    data = {arm: load(path) for arm, path in ARMS.items()}
    b_rows, b_sets = data["backlog"]
    s_rows, _ = data["shift"]
    scenarios = sys.argv[1].split(",") if len(sys.argv) > 1 else sorted(
        {k[0] for k in b_rows if k[1] in LEARNED})
    print("| scenario | controller | J_worst eval: shift | backlog | backlog − shift [95 %] "
          "| group 0: shift | backlog | backlog − shift | never inserted: shift | backlog |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for s in scenarios:
        groups = sorted(g for (sc, g), st in b_sets.items() if sc == s)
        evaluation = [g for g in groups if b_sets[(s, g)] == "evaluation"]
        for c in LEARNED:
            if (s, c, "g0-original") not in b_rows:
                continue
            paired = []
            for g in evaluation:
                a, b = s_rows[(s, c, g)], b_rows[(s, c, g)]
                seeds = sorted(set(a) & set(b))
                paired.append([(float(a[k]["delay_s"]), float(b[k]["delay_s"])) for k in seeds])
            ws = worst(paired, lambda p: [x for x, _ in p])
            wb = worst(paired, lambda p: [y for _, y in p])
            rng = random.Random(29)
            boot = []
            for _ in range(DRAWS):
                drawn = [[p[rng.randrange(len(p))] for _ in p] for p in paired]
                boot.append(worst(drawn, lambda p: [y for _, y in p])
                            - worst(drawn, lambda p: [x for x, _ in p]))
            boot.sort()
            lo, hi = boot[int(0.025 * DRAWS)], boot[int(0.975 * DRAWS) - 1]
            a0, b0 = s_rows[(s, c, "g0-original")], b_rows[(s, c, "g0-original")]
            seeds0 = sorted(set(a0) & set(b0))
            g0s = statistics.fmean(float(a0[k]["delay_s"]) for k in seeds0)
            g0b = statistics.fmean(float(b0[k]["delay_s"]) for k in seeds0)
            d, h = mean_ci([float(b0[k]["delay_s"]) - float(a0[k]["delay_s"]) for k in seeds0])
            ni = {}
            for arm, rows in (("shift", s_rows), ("backlog", b_rows)):
                values = [float(r["never_inserted"]) for g in groups
                          for r in rows[(s, c, g)].values()]
                ni[arm] = statistics.fmean(values)
            print(f"| {s} | {c} | {ws:.2f} | {wb:.2f} | {wb - ws:+.2f} [{lo:+.2f}, {hi:+.2f}] "
                  f"| {g0s:.2f} | {g0b:.2f} | {d:+.2f} ± {h:.2f} "
                  f"| {ni['shift']:.0f} | {ni['backlog']:.0f} |")


if __name__ == "__main__":
    main()

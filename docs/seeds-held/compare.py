#!/usr/bin/env python3
"""docs/seeds-held/compare.py [SEEDS]: issue 32's Must-show table from the kept results.csv files.

For each training seed and arm (before/: the paper's rule, the 0.5 blend; after/: held episodes),
J_avg and J_worst of the mean queue (vehicles) over the nine groups 0-8 for max-pressure, MARL,
DR-MARL and the fine-tuned weights (dr-marl-tuned); whether DR-MARL's J_worst is below MARL's and
max-pressure's and its J_avg at or below both; group 8's paired DR-MARL - MARL difference (mean
+- 95 % Student t over the seeds both ran); and how many group-6 rollouts gridlock (more than 100
vehicles still waiting to enter at the end, `backlog`).

With --g6-first N the measurement before e3fa03b is rebuilt from the same files: only the first
N rollouts of group 6 (rollout r runs SUMO seed 1000 + r under every controller and count, so
they are exactly the rollouts a 10-rollout run evaluates)."""
import csv, math, os, statistics, sys

HERE = os.path.dirname(os.path.abspath(__file__))
CONTROLLERS = ("max-pressure", "marl", "dr-marl", "dr-marl-tuned")
# Two-sided 95 % Student t quantiles by degrees of freedom.
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
       10: 2.228, 14: 2.145, 19: 2.093, 29: 2.045, 34: 2.032}


def t95(df):
    return T95.get(df) or T95[max(k for k in T95 if k <= df)]


def load(arm, seed, g6_first):
    rows = list(csv.DictReader(open(os.path.join(HERE, arm, f"seed-{seed}", "results.csv"))))
    if g6_first:
        rows = [r for r in rows if r["group"] != "6" or int(r["rollout"]) < g6_first]
    return rows


def group_means(rows, controller):
    by = {}
    for r in rows:
        if r["controller"] == controller:
            by.setdefault(int(r["group"]), []).append(float(r["mean_queue"]))
    return {g: statistics.mean(v) for g, v in by.items()}


def paired(rows, a, b, group):
    def pick(c):
        return {int(r["rollout"]): float(r["mean_queue"]) for r in rows if r["controller"] == c and r["group"] == str(group)}
    x, y = pick(a), pick(b)
    d = [y[k] - x[k] for k in sorted(set(x) & set(y))]
    half = t95(len(d) - 1) * statistics.stdev(d) / math.sqrt(len(d))
    return statistics.mean(d), half


def main():
    args = sys.argv[1:]
    g6_first = 0
    if "--g6-first" in args:
        i = args.index("--g6-first")
        g6_first = int(args[i + 1])
        del args[i:i + 2]
    seeds = [int(s) for s in (args[0] if args else "1,2,3").split(",")]
    arms = [a for a in ("before", "after") if os.path.isdir(os.path.join(HERE, a))]
    print("| seed | arm | " + " | ".join(CONTROLLERS) + " | J_worst below MARL / MP | J_avg at or below both "
          "| group 8 DR-MARL - MARL | g6 gridlocks " + " / ".join(CONTROLLERS) + " |")
    print("|---:|---|" + "---|" * (len(CONTROLLERS) + 4))
    for seed in seeds:
        for arm in arms:
            if not os.path.isfile(os.path.join(HERE, arm, f"seed-{seed}", "results.csv")):
                continue
            rows = load(arm, seed, g6_first)
            j = {}
            cells = []
            for c in CONTROLLERS:
                means = group_means(rows, c)
                worst = max(means, key=means.get)
                j[c] = (statistics.mean(means.values()), means[worst])
                cells.append(f"{j[c][0]:.2f} / {j[c][1]:.2f} ({worst})")
            dr, marl, mp = j["dr-marl"], j["marl"], j["max-pressure"]
            below = f"{'yes' if dr[1] < marl[1] else 'no'} / {'yes' if dr[1] < mp[1] else 'no'}"
            avg = "yes" if dr[0] <= marl[0] and dr[0] <= mp[0] else "no"
            m, h = paired(rows, "marl", "dr-marl", 8)
            g6 = []
            for c in CONTROLLERS:
                six = [r for r in rows if r["controller"] == c and r["group"] == "6"]
                g6.append(f"{sum(float(r['backlog']) > 100 for r in six)}")
            n6 = len([r for r in rows if r["controller"] == "marl" and r["group"] == "6"])
            print(f"| {seed} | {arm} | " + " | ".join(cells) + f" | {below} | {avg} | {m:+.2f} ± {h:.2f} | "
                  + " / ".join(g6) + f" of {n6} |")


if __name__ == "__main__":
    main()

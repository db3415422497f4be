#!/usr/bin/env python3
"""docs/seeds-avg/compare.py [SEEDS]: issue 32's Must-show table for tail averaging.

Three rules for the evaluated DR-MARL, per training seed:
- `before`: docs/seeds-held/before (the kept run): the 0.5 blend of its fine-tuning's last checkpoint;
- `last`: this folder's fine-tuning (a new one, from the same baseline and estimator), the same rule
  (`dr-marl-last`);
- `average`: the same fine-tuning, the 0.5 blend of the mean of its last four checkpoints (`dr-marl`).
For each: J_avg and J_worst of the mean queue (vehicles) over groups 0-8 for max-pressure, MARL and
the rule's DR-MARL; whether DR-MARL's J_worst is below MARL's and max-pressure's, and its J_avg at or
below both; group 8's paired DR-MARL - MARL difference (mean +- 95 % Student t); whether every
Must-show line holds; and the group-6 rollouts that gridlock (more than 100 vehicles still waiting to
enter at the end). Then the largest difference between a classical controller's record here and the kept run's (the
evaluation is deterministic given the policy and the seed; MARL here is trained again, so it differs)."""
import csv, math, os, statistics, sys

HERE = os.path.dirname(os.path.abspath(__file__))
BEFORE = os.path.join(HERE, "..", "seeds-held", "before")
RULES = (("before", BEFORE, "dr-marl"), ("last", HERE, "dr-marl-last"), ("average", HERE, "dr-marl"))
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
       10: 2.228, 14: 2.145, 19: 2.093, 29: 2.045, 34: 2.032}


def t95(df):
    return T95.get(df) or T95[max(k for k in T95 if k <= df)]


def load(folder, seed):
    path = os.path.join(folder, f"seed-{seed}", "results.csv")
    return list(csv.DictReader(open(path))) if os.path.isfile(path) else None


def j(rows, controller):
    by = {}
    for r in rows:
        if r["controller"] == controller:
            by.setdefault(int(r["group"]), []).append(float(r["mean_queue"]))
    means = {g: statistics.mean(v) for g, v in by.items()}
    worst = max(means, key=means.get)
    return statistics.mean(means.values()), means[worst], worst


def paired(rows, a, b, group):
    def pick(c):
        return {int(r["rollout"]): float(r["mean_queue"]) for r in rows if r["controller"] == c and r["group"] == str(group)}
    x, y = pick(a), pick(b)
    d = [y[k] - x[k] for k in sorted(set(x) & set(y))]
    return statistics.mean(d), t95(len(d) - 1) * statistics.stdev(d) / math.sqrt(len(d))


def gridlocks(rows, controller):
    six = [r for r in rows if r["controller"] == controller and r["group"] == "6"]
    return sum(float(r["backlog"]) > 100 for r in six), len(six)


def main():
    seeds = [int(s) for s in (sys.argv[1] if len(sys.argv) > 1 else "1,2,3").split(",")]
    print("| seed | rule | max-pressure | MARL | DR-MARL | J_worst below MARL / MP | J_avg at or below both "
          "| group 8 DR-MARL - MARL | every line | g6 gridlocks MP / MARL / DR-MARL |")
    print("|---:|---|---|---|---|---|---|---|---|---|")
    passed = {}
    for seed in seeds:
        for rule, folder, label in RULES:
            rows = load(folder, seed)
            if rows is None or not any(r["controller"] == label for r in rows):
                continue
            mp, marl, dr = j(rows, "max-pressure"), j(rows, "marl"), j(rows, label)
            below = (dr[1] < marl[1], dr[1] < mp[1])
            avg = dr[0] <= marl[0] and dr[0] <= mp[0]
            m, h = paired(rows, "marl", label, 8)
            ok = all(below) and avg and m - h <= 0
            passed.setdefault(rule, []).append(ok)
            cell = lambda x: f"{x[0]:.2f} / {x[1]:.2f} ({x[2]})"
            g6 = " / ".join(f"{gridlocks(rows, c)[0]}" for c in ("max-pressure", "marl", label))
            yn = lambda b: "yes" if b else "no"
            print(f"| {seed} | {rule} | {cell(mp)} | {cell(marl)} | {cell(dr)} | {yn(below[0])} / {yn(below[1])} "
                  f"| {yn(avg)} | {m:+.2f} ± {h:.2f} | {yn(ok)} | {g6} of {gridlocks(rows, 'marl')[1]} |")
    print()
    for rule, oks in passed.items():
        print(f"{rule}: every Must-show line on {sum(oks)} of {len(oks)} seeds")
    for seed in seeds:
        a, b = load(BEFORE, seed), load(HERE, seed)
        if a is None or b is None:
            continue
        key = lambda r: (r["controller"], r["group"], r["rollout"])
        old = {key(r): float(r["mean_queue"]) for r in a}
        both = [(old[key(r)], float(r["mean_queue"]), r["controller"]) for r in b
                if key(r) in old and r["controller"] in ("fixed-time", "webster", "max-pressure")]
        worst = max((abs(x - y) for x, y, _ in both), default=float("nan"))
        print(f"seed {seed}: {len(both)} classical records in both runs, largest difference {worst:.6f} vehicles")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""docs/seeds-25/gridlock.py: how often each controller gridlocks group 6 (the cross-town
diagonal) in the quick budget's evaluation, over every seeds run kept in docs/.

A rollout counts as gridlocked when more than 100 vehicles are still waiting to enter at its end
(`backlog` in results.csv). Every evaluation rollout r of every controller runs SUMO seed
1000 + r, so the same r gridlocking under several controllers is the demand's draw, not the
controller. Policies are counted once each: a `before/` folder derived from `after/` (the
seeds-blends and seeds-25 ones) shares after's MARL and fine-tuned weights and differs only in
its DR-MARL blend; seeds-quick's before/ and after/ were separate training runs. seeds-held's
after/ is derived from its before/ the other way: it shares before's MARL and retrains DR-MARL,
so there the two DR-MARL policies count and MARL does not. seeds-held evaluates 35 rollouts of
group 6, the others 10."""
import collections, csv, glob

DERIVED = ("docs/seeds-blends/before/", "docs/seeds-25/before/")
RETRAINED_DR_MARL = ("docs/seeds-held/after/",)
totals = collections.defaultdict(lambda: [0, 0])
by_rollout = collections.defaultdict(collections.Counter)
for path in sorted(glob.glob("docs/seeds-*/*/seed-*/results.csv")):
    rows = list(csv.DictReader(open(path)))
    parts = []
    for controller in ("max-pressure", "marl", "dr-marl", "dr-marl-tuned"):
        group6 = [r for r in rows if r["controller"] == controller and r["group"] == "6"]
        if not group6:
            continue
        locked = [r["rollout"] for r in group6 if float(r["backlog"]) > 100]
        parts.append(f"{controller} {len(locked)}/{len(group6)} [{','.join(locked)}]")
        distinct = controller == "dr-marl" or not path.startswith(DERIVED)
        if path.startswith(RETRAINED_DR_MARL):
            distinct = controller in ("dr-marl", "dr-marl-tuned")
        if controller == "max-pressure":
            distinct = not totals[controller][1]  # one fixed policy: count it once
        if distinct:
            totals[controller][0] += len(locked)
            totals[controller][1] += len(group6)
            by_rollout[controller].update(locked)
    print(f"{path}: " + "; ".join(parts))
print()
for controller, (locked, rollouts) in totals.items():
    common = ", ".join(f"r{r}: {n}" for r, n in sorted(by_rollout[controller].items(), key=lambda x: -x[1]))
    print(f"{controller:14s} gridlocked {locked}/{rollouts} rollouts of group 6 ({100 * locked / rollouts:.0f} %); by rollout: {common}")

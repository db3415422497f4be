#!/usr/bin/env python3
"""docs/soak-31/analyse.py DIR...: the soak's curves from each run's saved learner log
(DIR/<run>-learner.jsonl), binned as the soak bins them (8 bins over the trained env steps
every run reaches), and, for every run judged against all the others (leave one out):
- the soak's curve check (disturbed bin mean within the others' pooled mean ± 2 sd);
- the run's bin means beside the others' bin means (min, max), per bin;
- its final level (mean of the last two bins) against the others' lowest final level."""
import json, statistics as st, sys
from pathlib import Path

def curve(path):
    steps, points = 0.0, []
    for line in open(path):
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if e.get("event") != "update":
            continue
        steps += e["episodes"] * e["mean_episode_steps"]
        points.append((steps, e["mean_episode_reward"] / max(e["mean_episode_steps"], 1.0)))
    return points

for d in map(Path, sys.argv[1:]):
    runs = {p.name[: -len("-learner.jsonl")]: curve(p) for p in sorted(d.glob("*-learner.jsonl"))}
    reach = min(c[-1][0] for c in runs.values())
    bins = 8
    edges = [reach * b / bins for b in range(bins + 1)]
    means = {r: [st.mean([y for x, y in c if edges[b] < x <= edges[b + 1]] or [float("nan")]) for b in range(bins)]
             for r, c in runs.items()}
    print(f"== {d}: runs {', '.join(runs)}; {reach:.0f} env steps compared in {bins} bins")
    print("bin means: " + "; ".join(f"{r} " + " ".join(f"{m:+.2f}" for m in ms) for r, ms in means.items()))
    for r, c in runs.items():
        others = [o for o in runs if o != r]
        outside = []
        for b in range(bins):
            pooled = [y for o in others for x, y in runs[o] if edges[b] < x <= edges[b + 1]]
            mean, sd = st.mean(pooled), st.stdev(pooled)
            if abs(means[r][b] - mean) > 2 * sd:
                outside.append(b)
        final = st.mean(means[r][-2:])
        finals = [st.mean(means[o][-2:]) for o in others]
        print(f"  {r:8s} soak band: outside in bins {outside or '-'}; final level {final:+.2f}, others' "
              f"{min(finals):+.2f}..{max(finals):+.2f}")

#!/usr/bin/env python3
"""docs/soak-31/analyse.py DIR...: the soak's two curve checks (launcher/src/soak.rs:
restart_check and learning_check) replayed from the saved learner logs (DIR/<run>-learner.jsonl)
of several soaks, to measure their false alarms on undisturbed runs.

The undisturbed runs are every run of a soak made with `--kills none` (its stdout.jsonl has a
`false alarms` line) and the twins of the others. Each is judged:
- across a learner restart that did not happen, at half its updates (and at 30-70 %) (the clock is the update's
  index; the saved logs hold no read times): the 8 updates after against the 8 before, allowed
  to lose half of the gain from the run's first 8;
- against every 3 of the other undisturbed runs as its twins: its gain (mean reward per step over
  the last quarter of the env steps all four reach, minus over the first eighth) at least half
  the smallest twin's.
Disturbed runs are judged too, against their own soak's twins (and at their real restart when
the learner was killed), and listed apart."""
import itertools, json, statistics as st, sys
from pathlib import Path

WINDOW, MAY_LOSE = 8, 0.5

def restart_index(path):
    """The update index of the learner's first update after a restart (its version does not rise)."""
    versions = [json.loads(l)["policy_version"] for l in open(path) if '"event":"update"' in l]
    return next((k for k in range(1, len(versions)) if versions[k] <= versions[k - 1]), None)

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

def restart(c, k):
    first = st.mean(y for _, y in c[:WINDOW])
    before = st.mean(y for _, y in c[k - WINDOW:k])
    after = st.mean(y for _, y in c[k:k + WINDOW])
    lowest = before - MAY_LOSE * max(before - first, 0.0)
    return after - lowest

def gain(c, reach):
    first = st.mean(y for x, y in c if x <= reach / 8)
    end = st.mean(y for x, y in c if 0.75 * reach < x <= reach)
    return end - first, end

def learning(c, twins):
    reach = min(p[-1][0] for p in [c] + list(twins))
    least = min(gain(t, reach)[0] for t in twins)
    return gain(c, reach)[0] - (1 - MAY_LOSE) * least

undisturbed, disturbed = {}, {}
for d in map(Path, sys.argv[1:]):
    stdout = (d / "stdout.jsonl").read_text()
    none = '"false alarms"' in stdout
    kill_t = None
    for line in stdout.splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if e.get("soak") == "kill" and e.get("target") == "learner":
            kill_t = e["t_s"]
    for p in sorted(d.glob("*-learner.jsonl")):
        run = p.name[: -len("-learner.jsonl")]
        if none or run != "chaos":
            undisturbed[f"{d.name}/{run}"] = curve(p)
        else:
            disturbed[f"{d.name}/{run}"] = (curve(p), restart_index(p))

print(f"{len(undisturbed)} undisturbed runs")
for name, c in undisturbed.items():
    reach = c[-1][0]
    g, end = gain(c, reach)
    print(f"  {name:22s} {len(c):4d} updates, {reach:7.0f} env steps, own gain {g:+.2f} to {end:+.2f}, "
          f"restart margin at half {restart(c, len(c) // 2):+.2f}")
restart_fails = sum(restart(c, len(c) // 2) < 0 for c in undisturbed.values())
positions = [restart(c, int(len(c) * f)) for c in undisturbed.values() for f in (0.3, 0.4, 0.5, 0.6, 0.7)]
margins = []
for name, c in undisturbed.items():
    others = [o for o in undisturbed if o != name]
    for twins in itertools.combinations(others, 3):
        margins.append((learning(c, [undisturbed[t] for t in twins]), name, twins))
fails = [m for m in margins if m[0] < 0]
print(f"restart check: {restart_fails} of {len(undisturbed)} undisturbed runs fail at half their updates; "
      f"{sum(m < 0 for m in positions)} of {len(positions)} at 30, 40, 50, 60 and 70 % (smallest margin {min(positions):+.2f})")
print(f"learning check: {len(fails)} of {len(margins)} trials fail (each run against every 3 others); "
      f"smallest margin {min(margins)[0]:+.2f} ({min(margins)[1]} against {', '.join(min(margins)[2])})")
for name, (c, k) in disturbed.items():
    soak = name.split("/")[0]
    twins = [undisturbed[t] for t in undisturbed if t.startswith(soak + "/")]
    at = f", restart margin at its restart (update {k + 1}) {restart(c, k):+.2f}" if k else ""
    print(f"  disturbed {name}: learning margin {learning(c, twins):+.2f} against its {len(twins)} twins{at}")

"""Summarises docs/tensorboard/ab.sh: per arm, the learner's update time (median over every update
but the first of every run) and the learner's environment steps per second at its last update;
then the paired differences (with writer minus without) with a 95 % t interval."""
import glob
import json
import statistics as st
import sys

T95 = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}
out, pairs = sys.argv[1], int(sys.argv[2])


def run(arm, i):
    lines = [json.loads(l) for l in open(f"{out}/{arm}{i}/learner.jsonl") if l.startswith("{")]
    updates = [l for l in lines if l.get("event") == "update"]
    actor = []
    for path in glob.glob(f"{out}/{arm}{i}/actor-*.jsonl"):
        actor += [l["steps_per_s"] for l in map(json.loads, filter(lambda l: l.startswith("{"), open(path)))
                  if l.get("event") == "episode"]
    return st.median(u["update_s"] for u in updates[1:]), updates[-1]["env_steps_per_s"], st.median(actor)


runs = {arm: [run(arm, i) for i in range(1, pairs + 1)] for arm in ("on", "off")}
for arm, rs in runs.items():
    print(json.dumps({"arm": "writer" if arm == "on" else "no writer", "runs": len(rs),
                      "update_s_median": [round(r[0], 4) for r in rs],
                      "learner_env_steps_per_s": [round(r[1], 1) for r in rs],
                      "actor_episode_steps_per_s_median": [round(r[2], 1) for r in rs]}))
for k, name in enumerate(("update_s", "learner_env_steps_per_s", "actor_episode_steps_per_s")):
    d = [a[k] - b[k] for a, b in zip(runs["on"], runs["off"])]
    half = T95.get(len(d), 2.0) * st.stdev(d) / len(d) ** 0.5 if len(d) > 1 else float("nan")
    base = st.mean(b[k] for b in runs["off"])
    print(json.dumps({"paired_difference": name, "mean": round(st.mean(d), 4), "ci95_half": round(half, 4),
                      "relative_to_no_writer": round(st.mean(d) / base, 4)}))

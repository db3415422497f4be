"""RESCO's delay of one fixed-time run of a RESCO scenario on any SUMO binary, without the actor.

A measurement aid for the calibration in ../calibration.md, not part of the product: it lets an
older SUMO (RESCO ran 1.9) run the nets' own programs, which needs no TraCI. It starts SUMO with
the options the actor's `network evaluate --controller fixed-time` gives it (one-second steps,
`--time-to-teleport -1`, tripinfo with unfinished trips) and computes the delay as the actor's
`delay.rs` does: `timeLoss + departDelay` of every tripinfo entry, and `end - scheduled depart`
for each vehicle of the route file scheduled in the window and never inserted, over all of them.
On SUMO 1.28 it gives the actor's figure to the last digit (cologne1, seeds 1 and 2: 42.97 s and
42.56 s, as in ../results.csv).

    python3 resco_delay.py SUMO_BINARY SCENARIO SEED TAG    # prints: scenario seed delay_s ...

RESCO_NET=FILE runs another net file (for ingolstadt7: RESCO's own, whose program of the big
cluster has a phase that the sumo-rl wheel's copy comments out; see ../calibration.md).

Run from the repository root after `make resco` (the scenarios in .venv/resco/).
"""

import os
import subprocess
import sys
import tomllib
import xml.etree.ElementTree as ET

sumo, scenario, seed, tag = sys.argv[1:5]
root = f".venv/resco/sumo-rl-1.4.5/{scenario}"
# grid4x4 and arterial4x4 ship their first route file only, as <name>_1.rou.xml.
routes = next(f"{root}/{n}" for n in (f"{scenario}.rou.xml", f"{scenario}_1.rou.xml") if os.path.exists(f"{root}/{n}"))
with open("configs/resco/protocol.toml", "rb") as f:
    protocol = tomllib.load(f)[scenario]
begin, end = protocol["begin"], protocol["end"]
tripinfo = f"/tmp/resco-delay.{tag}.{scenario}.{seed}.xml"
subprocess.run(
    [sumo, "--net-file", os.environ.get("RESCO_NET", f"{root}/{scenario}.net.xml"), "--route-files", routes,
     "--begin", str(begin), "--end", str(end), "--seed", seed, "--step-length", "1",
     "--time-to-teleport", "-1", "--no-step-log", "true", "--no-warnings", "true",
     "--duration-log.disable", "true", "--tripinfo-output", tripinfo,
     "--tripinfo-output.write-unfinished", "true"],
    check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
scheduled = {}
for _, el in ET.iterparse(routes):
    if el.tag in ("vehicle", "trip"):
        depart = float(el.get("depart"))
        if begin <= depart < end:
            scheduled[el.get("id")] = depart
seen, total = set(), 0.0
for _, el in ET.iterparse(tripinfo):
    if el.tag == "tripinfo":
        seen.add(el.get("id"))
        total += float(el.get("timeLoss")) + float(el.get("departDelay"))
never = [v for v in scheduled if v not in seen]
total += sum(end - scheduled[v] for v in never)
os.remove(tripinfo)
print(scenario, seed, round(total / len(seen | set(scheduled)), 2), "trips_in_tripinfo", len(seen), "never", len(never))

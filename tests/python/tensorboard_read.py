"""Reads every run under a TensorBoard log folder with TensorBoard's own reader and prints
{run: {tag: [[step, value], ...]}} as JSON (tests/tests/pipeline.rs checks it).

Usage: tensorboard_read.py LOGDIR
"""

import json
import os
import sys

from tensorboard.backend.event_processing import event_accumulator


def main() -> None:
    logdir = sys.argv[1]
    runs = {}
    for folder, _, files in sorted(os.walk(logdir)):
        if not any(f.startswith("events.out.tfevents.") for f in files):
            continue
        acc = event_accumulator.EventAccumulator(folder, size_guidance={event_accumulator.SCALARS: 0})
        acc.Reload()
        run = os.path.relpath(folder, logdir)
        runs[run] = {tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    json.dump(runs, sys.stdout)


if __name__ == "__main__":
    main()

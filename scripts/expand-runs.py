#!/usr/bin/env python3
"""Expand the run list of scripts/px4-sitl.sh and scripts/ardupilot-sitl.sh.

Usage: expand-runs.py SEED HOVER_MIN HOVER_MAX RUN...

Prints one run per line. `random:N` becomes N runs `fail:MOTOR:HOVER_S`, a
motor 1-4 and a hover time uniform in HOVER_MIN..HOVER_MAX s, the same for
the same SEED (both scripts draw the same failures from it); every other run
is printed as given.
"""
import random
import sys


def expand(seed, lo, hi, runs):
    rng = random.Random(seed)
    for run in runs:
        if run.startswith("random:"):
            count = run[len("random:"):]
            if not count.isdigit():
                sys.exit(f"{run}: random:N needs a count N >= 0")
            for _ in range(int(count)):
                yield f"fail:{rng.randint(1, 4)}:{rng.uniform(lo, hi):.1f}"
        else:
            yield run


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    seed, lo, hi = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    for line in expand(seed, lo, hi, sys.argv[4:]):
        print(line)

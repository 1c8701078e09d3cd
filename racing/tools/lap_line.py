#!/usr/bin/env python3
"""The line of one lap of a `fly` trajectory: path length, mean speed and height range.

    python3 racing/tools/lap_line.py runs/fly/<run>/trajectory.csv [--lap N]

Reads the `trajectory.csv` that `fly --out <dir>` writes (columns t, px, py, pz, laps, ...),
keeps the rows whose `laps` column equals N (default 1: the second lap, the first after the
standing start), and prints the lap's path length (m, the sum of the distances between
consecutive samples), its duration (s), the mean speed (length / duration, m/s) and the lowest
and highest `pz` (m above the floor). Standard library only.
"""
import argparse
import csv
import math
import sys


def lap_line(path, lap):
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["laps"]) == lap]
    if len(rows) < 2:
        return None
    pts = [(float(r["px"]), float(r["py"]), float(r["pz"])) for r in rows]
    length = sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))
    duration = float(rows[-1]["t"]) - float(rows[0]["t"])
    z = [p[2] for p in pts]
    return length, duration, min(z), max(z)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trajectories", nargs="+")
    ap.add_argument("--lap", type=int, default=1, help="lap index (0 = the first)")
    args = ap.parse_args()
    status = 0
    for p in args.trajectories:
        got = lap_line(p, args.lap)
        if got is None:
            print(f"{p}: no lap {args.lap} in the file", file=sys.stderr)
            status = 1
            continue
        length, duration, zmin, zmax = got
        print(
            f"{p}: {length:.1f} m in {duration:.2f} s, {length / duration:.2f} m/s, "
            f"height {zmin:.2f}-{zmax:.2f} m"
        )
    sys.exit(status)


if __name__ == "__main__":
    main()

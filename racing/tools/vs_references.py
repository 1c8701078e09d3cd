#!/usr/bin/env python3
"""Lap times of evaluated policies against the best fixed-TWR reference at each point.

    python3 racing/tools/vs_references.py [--refs results/splits-twr,results/splits-twr-ref-budget] EVAL.csv...

Each EVAL.csv is an `eval` output (`eval --policy P --out DIR` writes DIR/eval.csv). The
references are the `fixed-*` run folders under the given studies (their `eval.csv`, one point
each); at each TWR of an EVAL.csv the best reference lap within 0.006 of TWR is the bar. Prints,
per file, the lap time relative to that bar at each point, the mean and the max over the points
that have a reference, and the points that crashed or timed out.
"""
import csv, glob, os, sys

def read(path):
    with open(path) as f:
        return list(csv.DictReader(f))

def main(argv):
    refs = ["results/splits-twr", "results/splits-twr-ref-budget"]
    files = []
    i = 0
    while i < len(argv):
        if argv[i] == "--refs":
            refs = argv[i + 1].split(","); i += 2
        else:
            files.append(argv[i]); i += 1
    best = {}
    for study in refs:
        for p in glob.glob(os.path.join(study, "fixed-*", "eval.csv")):
            for r in read(p):
                if r["crashed"] == "true" or r["timed_out"] == "true":
                    continue
                t, lap = float(r["cond0"]), float(r["mean_lap_time_s"])
                key = round(t, 2)
                if key not in best or lap < best[key][0]:
                    best[key] = (lap, os.path.basename(os.path.dirname(p)))
    for f in files:
        rows = read(f)
        rel, failed = [], []
        cells = []
        for r in rows:
            t = float(r["cond0"])
            if r["crashed"] == "true" or r["timed_out"] == "true":
                failed.append(f"{t:.3f}"); cells.append(f"{t:.2f}:FAIL"); continue
            lap = float(r["mean_lap_time_s"])
            ref = [v for k, v in best.items() if abs(k - t) < 0.006]
            if not ref:
                continue
            x = 100.0 * (lap / ref[0][0] - 1.0)
            rel.append(x); cells.append(f"{t:.2f}:{x:+.2f}")
        mean = sum(rel) / len(rel) if rel else float("nan")
        mx = max(rel) if rel else float("nan")
        print(f"{f}: {len(rows)} points, failed {len(failed)} {failed if failed else ''}; "
              f"vs best reference: mean {mean:+.2f} %, max {mx:+.2f} % over {len(rel)} points")
        print("   " + " ".join(cells))

if __name__ == "__main__":
    main(sys.argv[1:])

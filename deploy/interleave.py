"""Env steps/s of two runs that took turns on one machine
(deploy/bench-interleave.sh): run A against run B interval by interval.

Each evaluation interval (from one metrics.csv row to the next, the same
env steps in both runs) takes the difference of the rows' wall_s, the
run's own clock, which stops between turns. An interval that begins a
resumed turn also holds the shutdown before it and the restart (loading
the checkpoint, starting the services, Meta-World and the VLE): those
are listed apart, and the ratio is given both over all intervals (the
two runs' own ratio: each has the same restarts) and over the intervals
without a restart. A row marks the actor's step; the learner may then
still be up to `actor.max_lead` steps behind, so one interval can hold
up to that many steps of the learner's work more or less than the next:
single intervals swing, sums over adjacent intervals do not. turns.log
(first and last env step, Unix start and end of each turn) says where
the turns began and how far apart in time the two runs did the same
steps.

Usage: .venv/bin/python deploy/interleave.py runs/<prefix>-a runs/<prefix>-b
"""
import argparse
import csv
import json
import os
import statistics
import sys


def rows(run):
    """({env_steps: wall_s} of a run's metrics.csv (the last row per step),
    the oracle labels used at its last row)."""
    path = os.path.join(run, "metrics.csv")
    if not os.path.exists(path):
        sys.exit(f"{path}: missing; is {run} a run directory?")
    with open(path) as f:
        table = list(csv.DictReader(f))
    return {int(r["env_steps"]): float(r["wall_s"]) for r in table}, int(table[-1]["oracle_labels_used"]) if table else 0


def whole_wall_s(run):
    """The run's wall_s in summary.json: every turn, up to its end."""
    path = os.path.join(run, "summary.json")
    if not os.path.exists(path):
        sys.exit(f"{path}: missing; has {run} finished?")
    with open(path) as f:
        return json.load(f)["wall_s"]


def turns(run):
    """[(first step, last step, t0, t1)] of the run's turns.log."""
    path = os.path.join(run, "turns.log")
    if not os.path.exists(path):
        sys.exit(f"{path}: missing; was {run} written by deploy/bench-interleave.sh?")
    with open(path) as f:
        return [(int(a), int(b), float(c), float(d)) for a, b, c, d in (line.split() for line in f if line.strip())]


def intervals(wall, starts):
    """[(from step, to step, seconds, restart?)] between consecutive rows;
    the first step-0 interval counts the fresh start."""
    steps = [0] + sorted(wall)
    out = []
    for lo, hi in zip(steps, steps[1:]):
        t0 = wall.get(lo, 0.0)
        out.append((lo, hi, wall[hi] - t0, lo in starts and lo > 0))
    return out


def when(turn_list, step):
    """Unix time of the turn that ran the interval ending at `step`."""
    for first, last, t0, t1 in turn_list:
        if first < step <= last:
            return (t0 + t1) / 2
    return None


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a")
    p.add_argument("b")
    args = p.parse_args()
    (wa, labels_a), (wb, labels_b) = rows(args.a), rows(args.b)
    ta, tb = turns(args.a), turns(args.b)
    if sorted(wa) != sorted(wb):
        sys.exit(f"the runs' evaluation steps differ: {sorted(wa)} against {sorted(wb)}")
    ia = intervals(wa, {t[0] for t in ta})
    ib = intervals(wb, {t[0] for t in tb})
    print(f"A: {args.a}\nB: {args.b}\n")
    print("| env steps | A s | B s | A/B steps/s | restart | minutes apart |")
    print("| --- | --- | --- | --- | --- | --- |")
    steady, every = [], []
    for (lo, hi, sa, ra), (_, _, sb, rb) in zip(ia, ib):
        restart = ra or rb
        at_a, at_b = when(ta, hi), when(tb, hi)
        apart_s = "" if at_a is None or at_b is None else f"{abs(at_a - at_b) / 60:.0f}"
        print(f"| {lo}-{hi} | {sa:.1f} | {sb:.1f} | {sb / sa:.3f} | {'yes' if restart else ''} | {apart_s} |")
        every.append((sa, sb))
        if not restart:
            steady.append((sa, sb))
    print()
    for label, part in (("all intervals", every), ("without restarts", steady)):
        sa, sb = sum(x for x, _ in part), sum(y for _, y in part)
        pair = [y / x for x, y in part]
        print(
            f"{label}: {len(part)} intervals, A {sa:.0f} s, B {sb:.0f} s, A's env steps/s {sb / sa:.3f} of B's"
            f" (per interval: median {statistics.median(pair):.3f}, {min(pair):.3f}-{max(pair):.3f})"
        )
    whole_a, whole_b = whole_wall_s(args.a), whole_wall_s(args.b)
    print(f"whole runs (summary.json's wall_s): A {whole_a:.0f} s, B {whole_b:.0f} s, A's env steps/s {whole_b / whole_a:.3f} of B's")
    print(f"oracle labels used: A {labels_a}, B {labels_b}")
    restarts_a = [s for lo, _, s, r in ia if r]
    restarts_b = [s for lo, _, s, r in ib if r]
    if restarts_a:
        print(f"intervals with a restart: A {', '.join(f'{s:.0f}' for s in restarts_a)} s; B {', '.join(f'{s:.0f}' for s in restarts_b)} s")


if __name__ == "__main__":
    main()

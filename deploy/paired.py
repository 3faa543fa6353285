"""Two methods paired by seed: per seed the mean of the last three
evaluations and the mean over the run's second half (evaluations after
half the run's env steps), then the mean difference A - B with a paired
t-test and a Wilcoxon signed-rank test (scipy's `ttest_rel` and
`wilcoxon`, two-sided) on each figure.

A run is a run directory (its name ends in -s<seed>, as bench-roved.sh
writes it) or, for a run whose files are gone, `s<seed>=<last3>/<half>`
with the figures recorded for it.

Usage: .venv/bin/python deploy/paired.py --a runs/x-s1 runs/x-s2 ... --b runs/y-s1 ...
"""
import argparse
import csv
import os
import re
import sys


def figures(item):
    """(seed, mean of last 3, mean of second half) of one run."""
    literal = re.fullmatch(r"s(\d+)=([0-9.]+)/([0-9.]+)", item)
    if literal:
        return int(literal[1]), float(literal[2]), float(literal[3])
    seed = re.search(r"-s(\d+)/?$", item)
    if not seed:
        sys.exit(f"{item}: neither a run directory named ...-s<seed> nor s<seed>=<last3>/<half>")
    if not os.path.isdir(item):
        sys.exit(f"{item}: no such run directory")
    if not os.path.exists(os.path.join(item, "summary.json")):
        sys.exit(f"{item}: no summary.json, the run has not finished")
    return (int(seed[1]), *success_figures(list(csv.DictReader(open(os.path.join(item, "metrics.csv"))))))


def success_figures(rows):
    """(mean of the last 3 evaluations, mean of the evaluations after half
    the run's env steps) of a run's metrics.csv rows."""
    succ = [float(r["eval_success_rate"]) for r in rows]
    half = float(rows[-1]["env_steps"]) / 2
    second = [x for x, r in zip(succ, rows) if float(r["env_steps"]) > half]
    return sum(succ[-3:]) / len(succ[-3:]), sum(second) / len(second)


def by_seed(items, flag):
    """{seed: (mean of last 3, mean of second half)}; one run per seed."""
    out = {}
    for seed, last3, half in map(figures, items):
        if seed in out:
            sys.exit(f"{flag}: two runs of seed {seed}; pairing needs one run per seed and method")
        out[seed] = (last3, half)
    return out


def main():
    from scipy import stats

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--a", nargs="+", required=True, help="runs of method A")
    p.add_argument("--b", nargs="+", required=True, help="runs of method B")
    args = p.parse_args()
    a, b = by_seed(args.a, "--a"), by_seed(args.b, "--b")
    seeds = sorted(set(a) & set(b))
    unpaired = sorted(set(a) ^ set(b))
    if unpaired:
        print(f"left out, no partner: seeds {unpaired}")
    if len(seeds) < 2:
        sys.exit("fewer than two paired seeds")
    print("| seed | A last 3 | B last 3 | A second half | B second half |")
    print("| --- | --- | --- | --- | --- |")
    for s in seeds:
        print(f"| {s} | {a[s][0]:.2f} | {b[s][0]:.2f} | {a[s][1]:.2f} | {b[s][1]:.2f} |")
    for i, name in enumerate(["mean of last 3", "mean of second half"]):
        xa = [a[s][i] for s in seeds]
        xb = [b[s][i] for s in seeds]
        diff = sum(x - y for x, y in zip(xa, xb)) / len(seeds)
        t = stats.ttest_rel(xa, xb)
        w = stats.wilcoxon(xa, xb)
        print(
            f"{name}: A {sum(xa) / len(xa):.2f}, B {sum(xb) / len(xb):.2f}, A - B {diff:+.2f} over {len(seeds)} seeds; "
            f"paired t = {t.statistic:.2f}, p = {t.pvalue:.3f}; Wilcoxon p = {w.pvalue:.3f}"
        )


if __name__ == "__main__":
    main()

"""Does the seed order the runs the same way in every cell? Each `--cell`
is one setting's runs, one per seed. The script keeps the seeds every cell
has and prints, for the mean of the last three evaluations, the share of
the variance that the seeds' means explain (a two-way layout, cells x
seeds, one run each), with a permutation test: seeds shuffled within each
cell, p = the share of shuffles whose seed sum of squares is at least the
observed one.

A run is a run directory (its name ends in -s<seed>) or, for a run whose
files were not kept, `s<seed>=<last3>/<half>` with the figures recorded
for it (as deploy/paired.py reads them).

Usage: .venv/bin/python deploy/seed_effect.py --cell runs/x-s1 runs/x-s2 ... --cell runs/y-s1 ...
"""
import argparse
import os
import re
import sys

import numpy as np

from paired import figures


def cell_name(items, k):
    m = re.fullmatch(r"(.+)-s\d+", os.path.basename(os.path.normpath(items[0])))
    return m.group(1) if m else f"cell {k}"


def seed_sum_of_squares(m):
    return m.shape[0] * ((m.mean(axis=0) - m.mean()) ** 2).sum()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", nargs="+", action="append", required=True, help="one setting's runs, one per seed")
    ap.add_argument("--shuffles", type=int, default=100_000)
    args = ap.parse_args()

    cells = []
    for k, items in enumerate(args.cell, 1):
        by_seed = {}
        for seed, last3, _ in map(figures, items):
            if seed in by_seed:
                sys.exit(f"--cell {k}: two runs of seed {seed}; a cell holds one run per seed")
            by_seed[seed] = last3
        cells.append((cell_name(items, k), by_seed))
    seeds = sorted(set.intersection(*(set(v) for _, v in cells)))
    if len(cells) < 2 or len(seeds) < 2:
        sys.exit(f"seed_effect: needs at least 2 cells sharing at least 2 seeds (common seeds: {seeds})")
    m = np.array([[v[s] for s in seeds] for _, v in cells])
    observed, total = seed_sum_of_squares(m), ((m - m.mean()) ** 2).sum()
    rng = np.random.default_rng(0)
    hits = sum(seed_sum_of_squares(np.array([rng.permutation(r) for r in m])) >= observed - 1e-12 for _ in range(args.shuffles))

    print("| cell | " + " | ".join(f"seed {s}" for s in seeds) + " |")
    print("| --- | " + " | ".join("---" for _ in seeds) + " |")
    for (name, _), r in zip(cells, m):
        print(f"| {name} | " + " | ".join(f"{x:.2f}" for x in r) + " |")
    print("| seed mean | " + " | ".join(f"{x:.2f}" for x in m.mean(axis=0)) + " |")
    share = observed / total if total > 0 else float("nan")
    print(f"\n{len(cells)} cells x {len(seeds)} seeds: the seeds explain {share:.2f} of the variance; permutation p = {hits / args.shuffles:.3f} ({args.shuffles} shuffles)")


if __name__ == "__main__":
    main()

"""Plot eval success rate against env steps. Runs named `<method>-s<seed>`
(e.g. rb-drawer-close-roved-b380-s1 and -s2) are one line per method: the
mean over seeds with a band from the lowest to the highest; the legend
gives the seeds and the oracle labels used (mean at the last evaluation).
Other runs get a line each.

usage: plot_success.py OUT.png LABEL=metrics.csv [LABEL=metrics.csv ...]
"""
import collections
import csv
import re
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main():
    out, runs = sys.argv[1], sys.argv[2:]
    groups = collections.OrderedDict()
    for spec in runs:
        label, path = spec.split("=", 1)
        with open(path) as f:
            rows = list(csv.DictReader(f))
        m = re.fullmatch(r"(.+)-s\d+", label)
        groups.setdefault(m.group(1) if m else label, []).append(rows)
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    for name, members in groups.items():
        by_step = collections.defaultdict(list)
        for rows in members:
            for r in rows:
                by_step[int(r["env_steps"])].append(float(r["eval_success_rate"]))
        xs = sorted(by_step)
        mean = [sum(by_step[x]) / len(by_step[x]) for x in xs]
        labels = [int(rows[-1]["oracle_labels_used"]) for rows in members if rows]
        used = sum(labels) / len(labels) if labels else 0
        seeds = f"{len(members)} seeds, " if len(members) > 1 else ""
        line = ax.plot(xs, mean, marker="o", markersize=3, label=f"{name} ({seeds}{used:.0f} oracle labels)")[0]
        if len(members) > 1:
            ax.fill_between(xs, [min(by_step[x]) for x in xs], [max(by_step[x]) for x in xs], color=line.get_color(), alpha=0.15)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("eval success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    main()

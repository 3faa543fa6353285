"""Plot eval success rate against env steps, one line per run.

usage: plot_success.py OUT.png LABEL=metrics.csv [LABEL=metrics.csv ...]
"""
import csv
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main():
    out, runs = sys.argv[1], sys.argv[2:]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for spec in runs:
        label, path = spec.split("=", 1)
        with open(path) as f:
            rows = list(csv.DictReader(f))
        xs = [int(r["env_steps"]) for r in rows]
        ys = [float(r["eval_success_rate"]) for r in rows]
        ax.plot(xs, ys, marker="o", markersize=3, label=label)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("eval success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    main()

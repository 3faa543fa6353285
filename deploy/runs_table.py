"""One line per run for BENCHMARKS.md: eval success at each evaluation, the
mean of the last three, the mean over the run's second half (evaluations
after half the run's env steps), the oracle labels used, env steps per second of
wall time, and ROVED's decision counts with the ground truth's agreement.

With --until STEPS a run is read as if it had ended at STEPS env steps: only
its evaluations up to STEPS count, and the labels, rates and counts are
those of its evaluation at STEPS. No schedule of a run depends on its total
length (rounds every `feedback.every` steps until a budget is spent), so
this is the run a shorter `run.total_env_steps` would have made, up to the
runs' own randomness.

Usage: .venv/bin/python deploy/runs_table.py [--until STEPS] runs/<name> [...]
"""
import argparse
import csv
import json
import os
import sys

from paired import success_figures


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--until", type=int, default=0, help="read each run as if it had ended at this many env steps (0: its end)")
    p.add_argument("runs", nargs="+")
    args = p.parse_args()
    print("| run | success at each eval | mean of last 3 | mean of second half | oracle labels | env steps/s | trusted / flipped / oracle (VLE rounds) | trusted precision | VLE label accuracy |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for run in args.runs:
        if not os.path.exists(os.path.join(run, "summary.json")):
            continue  # still running
        rows = list(csv.DictReader(open(os.path.join(run, "metrics.csv"))))
        if args.until:
            if not rows or int(float(rows[-1]["env_steps"])) < args.until:
                sys.exit(f"{run}: its last evaluation is before {args.until} env steps")
            rows = [r for r in rows if int(float(r["env_steps"])) <= args.until]
        if not rows:
            continue
        succ = [float(r["eval_success_rate"]) for r in rows]
        last3, second_mean = success_figures(rows)
        last = rows[-1]
        if args.until:
            steps, wall = float(last["env_steps"]), float(last["wall_s"])
        else:
            s = json.load(open(os.path.join(run, "summary.json")))
            steps, wall = s["services"]["learner"]["figures"].get("env_steps") or 0, s.get("wall_s")
        rate = steps / wall if wall else float("nan")
        g = lambda k: last.get(k) or "-"
        fmt = lambda k: f"{float(last[k]):.2f}" if last.get(k) else "-"
        print(
            f"| {os.path.basename(run.rstrip('/'))} | {' '.join(f'{x:.1f}' for x in succ)} | {last3:.2f} | {second_mean:.2f} | {last['oracle_labels_used']} | {rate:.1f} | "
            f"{g('vle_trusted')} / {g('vle_flipped')} / {g('vle_oracle')} | {fmt('trusted_precision')} | {fmt('vle_label_accuracy')} |"
        )


if __name__ == "__main__":
    main()

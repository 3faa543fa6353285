"""One line per run for BENCHMARKS.md: eval success at each evaluation, the
mean of the last three, the mean over the run's second half (evaluations
after half the run's env steps), the oracle labels used, env steps per second of
wall time, and ROVED's decision counts with the ground truth's agreement.

Usage: .venv/bin/python deploy/runs_table.py runs/<name> [...]
"""
import csv
import json
import os
import sys

from paired import success_figures

print("| run | success at each eval | mean of last 3 | mean of second half | oracle labels | env steps/s | trusted / flipped / oracle (VLE rounds) | trusted precision | VLE label accuracy |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
for run in sys.argv[1:]:
    if not os.path.exists(os.path.join(run, "summary.json")):
        continue  # still running
    rows = list(csv.DictReader(open(os.path.join(run, "metrics.csv"))))
    if not rows:
        continue
    succ = [float(r["eval_success_rate"]) for r in rows]
    last3, second_mean = success_figures(rows)
    s = json.load(open(os.path.join(run, "summary.json")))
    steps = s["services"]["learner"]["figures"].get("env_steps") or 0
    rate = steps / s["wall_s"] if s.get("wall_s") else float("nan")
    last = rows[-1]
    g = lambda k: last.get(k) or "-"
    fmt = lambda k: f"{float(last[k]):.2f}" if last.get(k) else "-"
    print(
        f"| {os.path.basename(run.rstrip('/'))} | {' '.join(f'{x:.1f}' for x in succ)} | {last3:.2f} | {second_mean:.2f} | {last['oracle_labels_used']} | {rate:.1f} | "
        f"{g('vle_trusted')} / {g('vle_flipped')} / {g('vle_oracle')} | {fmt('trusted_precision')} | {fmt('vle_label_accuracy')} |"
    )

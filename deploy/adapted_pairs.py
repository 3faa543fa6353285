"""Does a ROVED run's adapted VLE do better when its oracle saw the drawer
shut? For each drawer-close-v3 run with a `vle-report.json` (`roved-vle
report --run`'s figures, copied into the run directory) and an oracle
ledger (`oracle-ledger.jsonl` or its `.gz` copy), prints the adapted VLE's
label accuracy next to how many answered oracle queries held a segment
whose true return is at least half a shut segment's (drawer-close-v3 pays
10 a step with the drawer shut, so 250 of a 50-step segment's 500), and
how many held exactly one such segment. Then Spearman's rank correlation
of the accuracy with each share over the runs (scipy's `spearmanr`).

Usage: .venv/bin/python deploy/adapted_pairs.py <run dir> [<run dir> ...]
"""
import json
import os
import sys

from decisions import answer, records

SHUT = 250.0


def row(run):
    path = os.path.join(run, "vle-report.json")
    if not os.path.exists(path):
        sys.exit(f"{path}: no such file; run `roved-vle report --run {run} --out D` and copy D/report.json there")
    with open(path) as f:
        report = json.load(f)
    task = report["tasks"][0]
    name = os.path.basename(os.path.normpath(run))
    if task["task"] != "drawer-close-v3":
        sys.exit(f"{name}: a {task['task']} run; the shut-drawer share is drawer-close-v3's")
    answered = [r["returns"] for r in records(os.path.join(run, "oracle-ledger.jsonl"))
                if answer(r) is not None and r.get("returns")]
    n = max(len(answered), 1)
    shut = sum(1 for a, b in answered if max(a, b) >= SHUT)
    one = sum(1 for a, b in answered if max(a, b) >= SHUT > min(a, b))
    return {
        "run": name,
        # Reports written before `--mesh-detail` existed drew full meshes.
        "detail": report.get("mesh_detail", 1.0),
        "frozen": task["label_accuracy_mean"],
        "accuracy": task["adapted_label_accuracy_mean"],
        "answered": len(answered),
        "shut": shut / n,
        "one": one / n,
    }


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    rows = [row(run) for run in sys.argv[1:]]
    print("| run | mesh detail of the report | VLE label accuracy, frozen / adapted | answered oracle queries | with a shut segment | with exactly one |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['run']} | {r['detail']} | {r['frozen']:.3f} / {r['accuracy']:.3f} | {r['answered']} | {r['shut']:.3f} | {r['one']:.3f} |")
    if len(rows) >= 3:
        from scipy import stats

        for key, what in (("shut", "with a shut segment"), ("one", "with exactly one")):
            rho, p = stats.spearmanr([r["accuracy"] for r in rows], [r[key] for r in rows])
            print(f"Spearman, accuracy against the share {what}: {rho:.2f} (p = {p:.2f}, {len(rows)} runs)")

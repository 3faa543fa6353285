"""Summarises a ROVED run's decision log, per round: pairs per decision, and
(with the scripted teacher's free ground truth) the accuracy of the VLE's
labels, the precision of the trusted and flipped labels, and how often the
reward model's P_theta ranks the pair as the ground truth does. Pairs whose
true returns tie are not scored.

Usage: .venv/bin/python deploy/decisions.py runs/<name> [runs/<name> ...]
"""
import collections
import json
import os
import sys


def rate(hits):
    return f"{sum(hits) / len(hits):.2f} ({len(hits)})" if hits else "-"


def summary(run):
    rounds = collections.OrderedDict()
    with open(os.path.join(run, "decisions.jsonl")) as f:
        for line in f:
            r = json.loads(line)
            rounds.setdefault(r["request_id"], []).append(r)
    print(f"## {run}")
    print("| round | pairs | vle | vle-flipped | uncertain | oracle | tau_lower | VLE label accuracy | trusted precision | flipped precision | reward-model accuracy |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for rid, recs in rounds.items():
        c = collections.Counter(r["decision"] for r in recs)
        scored = [r for r in recs if r["truth_label"] is not None and r["truth_label"] != 0.5]
        vle = [r["vle_label"] == r["truth_label"] for r in scored if r["vle_label"] is not None]
        trusted = [r["label"] == r["truth_label"] for r in scored if r["decision"] == "vle"]
        flipped = [r["label"] == r["truth_label"] for r in scored if r["decision"] == "vle-flipped"]
        model = [(r["p_theta"] > 0.5) == (r["truth_label"] > 0.5) for r in scored if r["p_theta"] is not None and r["p_theta"] != 0.5]
        tau = recs[0]["tau_lower"]
        print(
            f"| {recs[0]['round'] if recs[0]['round'] is not None else '0 (oracle)'} | {len(recs)} | {c['vle']} | {c['vle-flipped']} | {c['uncertain']} | {c['oracle']} | "
            f"{'-' if tau is None else f'{tau:.2f}'} | {rate(vle)} | {rate(trusted)} | {rate(flipped)} | {rate(model)} |"
        )


for run in sys.argv[1:]:
    summary(run)

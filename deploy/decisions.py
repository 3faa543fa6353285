"""Summarises a ROVED run's decision log, per round: pairs per decision, and
(with the scripted teacher's free ground truth) the accuracy of the VLE's
labels, the precision of the trusted and flipped labels, and how often the
reward model's P_theta ranks the pair as the ground truth does. Pairs whose
true returns tie are not scored. With the run's last checkpoint, also the
preference buffer as it was at the end: of the VLE-labelled pairs, how many
were trained on, and how many of those with the ground truth's label
(after every re-filtering, flip and relabelling).

Usage: .venv/bin/python deploy/decisions.py runs/<name> [runs/<name> ...]
"""
import collections
import gzip
import json
import os
import struct
import sys

import numpy as np


def rate(hits):
    return f"{sum(hits) / len(hits):.2f} ({len(hits)})" if hits else "-"


def records(path):
    """The records of a JSON-lines log, in file order: `path` itself, or
    `path.gz` where only the compressed copy exists (as in `results/`)."""
    if not os.path.exists(path) and os.path.exists(path + ".gz"):
        f = gzip.open(path + ".gz", "rt")
    else:
        f = open(path)
    with f:
        for line in f:
            yield json.loads(line)


def answer(record):
    """The oracle's answer in an oracle-ledger record ("Left", "Right" or
    "Equal"), or None where the query was not answered."""
    outcome = record.get("outcome")
    return outcome.get("Answered") if isinstance(outcome, dict) else None


def rounds_of(path):
    """The records of a JSON-lines log that carries `request_id` (the
    decision log, the oracle ledger), grouped by round in file order."""
    rounds = collections.OrderedDict()
    for r in records(path):
        rounds.setdefault(r["request_id"], []).append(r)
    return rounds


def summary(run):
    rounds = rounds_of(os.path.join(run, "decisions.jsonl"))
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


def tensors(path):
    """The tensors of a safetensors file, as numpy arrays."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    kinds = {"F32": np.float32, "F64": np.float64, "U8": np.uint8, "U32": np.uint32, "I64": np.int64, "U64": np.uint64}
    out = {}
    for k, v in header.items():
        if k == "__metadata__":
            continue
        a, b = v["data_offsets"]
        out[k] = np.frombuffer(data[a:b], dtype=kinds[v["dtype"]]).reshape(v["shape"])
    return out


def mlp(w, h, hidden, out):
    """The forward pass of a checkpointed MLP (layers l0, l1, ...) on the
    rows of h: `hidden` after every layer but the last, `out` after it."""
    layers = len([k for k in w if k.endswith(".weight")])
    for layer in range(layers):
        h = h @ w[f"l{layer}.weight"].T + w[f"l{layer}.bias"]
        h = out(h) if layer == layers - 1 else hidden(h)
    return h


def reward_members(run):
    """The tensors of each reward model in a run's last checkpoint; exits
    with a message naming the directory when it holds none."""
    directory = os.path.join(run, "checkpoints", "latest")
    names = sorted(f for f in os.listdir(directory) if f.startswith("reward-") and f.endswith(".safetensors")) \
        if os.path.isdir(directory) else []
    if not names:
        sys.exit(f"{directory}: no reward-<i>.safetensors (a run that learned a reward, with a checkpoint)")
    return [tensors(os.path.join(directory, f)) for f in names]


def learned_reward(members, x):
    """The ensemble-mean learned reward of the rows x = [obs, action] under
    reward models (reward_members' list), as the learner computes it:
    LeakyReLU 0.01 hidden layers, tanh output."""
    leaky = lambda h: np.where(h > 0, h, 0.01 * h)  # noqa: E731
    return np.mean([mlp(w, x, leaky, np.tanh)[:, 0] for w in members], 0)


def buffer_at_end(run):
    """The VLE pairs of the final preference buffer against the ground
    truth. The buffer holds, in the log's order, the answered pairs of the
    first (oracle) round and every pair of each later round."""
    path = os.path.join(run, "checkpoints", "latest", "buffers.safetensors")
    if not os.path.exists(path):
        return
    t = tensors(path)
    mass, active = t["pref_right_mass"], t["pref_active"]
    order = [
        r for r in records(os.path.join(run, "decisions.jsonl")) if not (r["round"] is None and r["label"] is None)
    ]
    if len(order) != len(mass):
        print(f"buffer at the end: {len(mass)} pairs, the log accounts for {len(order)}; not scored")
        return
    vle = [(i, r) for i, r in enumerate(order) if r["round"] is not None and not (r["decision"] == "oracle" and r["label"] is not None)]
    scored = [(i, r) for i, r in vle if r["truth_label"] is not None and r["truth_label"] != 0.5]
    on = [(i, r) for i, r in scored if active[i]]
    right = sum(1 for i, r in on if float(mass[i]) == r["truth_label"])
    print(
        f"buffer at the end: {len(vle)} VLE pairs, {sum(int(active[i]) for i, _ in vle)} trained on; "
        f"of the {len(scored)} scored, {len(on)} trained on, {right} of them with the true label "
        f"(precision {right / max(len(on), 1):.2f}); left out: {len(scored) - len(on)}, "
        f"of which wrongly labelled by the VLE: {sum(1 for i, r in scored if not active[i] and r['vle_label'] != r['truth_label'])}"
    )


if __name__ == "__main__":
    for run in sys.argv[1:]:
        summary(run)
        buffer_at_end(run)

"""Where the learner's time went, feedback round by feedback round, for
one or more runs side by side.

The learner logs one line per feedback round once the round's labels are
trained on: the wall time since the previous round's (or since the
learner started or resumed) and each part of its thread's time in that
span, the heartbeat's names (sac_s, reward_train_s, adapt_s, relabel_s,
pair_sampling_s with the VLE labels, label_wait_s, idle_s, ...). A round
of a resumed run counts from the restart, so the work before the
shutdown in its span is not in it; such rounds are marked "resumed".

Usage: .venv/bin/python deploy/rounds.py runs/<a> [runs/<b> ...]
"""
import argparse
import os
import re
import sys

ROUND = re.compile(r"time since the last round: (?P<parts>.*?)\s+round=(?P<round>\d+)")
RESUMED = "resumed from "


def rounds(run):
    """[(round, {part: seconds}, resumed?)] of the run's learner log."""
    path = os.path.join(run, "logs", "learner.log")
    if not os.path.exists(path):
        sys.exit(f"{path}: missing; is {run} a run directory?")
    out, resumed = [], False
    with open(path, errors="replace") as f:
        for line in f:
            line = re.sub(r"\x1b\[[0-9;]*m", "", line)
            if RESUMED in line:
                resumed = True
            m = ROUND.search(line)
            if m:
                parts = {k: float(v) for k, v in (p.split("=") for p in m.group("parts").split())}
                out.append((int(m.group("round")), parts, resumed))
                resumed = False
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    a = p.parse_args()
    names = ["wall_s", "sac_s", "entropy_s", "reward_train_s", "adapt_s", "relabel_s", "pair_sampling_s", "vle_label_s", "label_wait_s", "idle_s"]
    for run in a.runs:
        table = rounds(run)
        print(f"## {run}: {len(table)} rounds")
        print("| round | " + " | ".join(names) + " | |")
        print("| --- " * (len(names) + 2) + "|")
        totals = {n: 0.0 for n in names}
        for r, parts, resumed in table:
            for n in names:
                totals[n] += parts.get(n, 0.0)
            cells = [f"{parts.get(n, 0.0):.2f}" for n in names]
            print(f"| {r} | " + " | ".join(cells) + f" | {'resumed' if resumed else ''} |")
        print("| all | " + " | ".join(f"{totals[n]:.2f}" for n in names) + " | |")
        print()


if __name__ == "__main__":
    main()

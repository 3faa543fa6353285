"""How many of a run's oracle queries compared segments of equal true
return, or of returns within 1e-6 of each other (a segment's return is
0-500 on drawer-close-v3, whose reward tails off to values like 1e-20), per
round of its oracle ledger (`oracle-ledger.jsonl`, which holds both
segments' true returns with every query). B-Pref's "oracle" teacher answers
an exact tie "left" and orders near ties by their difference
(`teacher.eps_equal = 0`); with `eps_equal > 0` it answers pairs closer
than `eps_equal` times its margin "equal".

Usage: .venv/bin/python deploy/oracle_ties.py runs/<name> [runs/<name> ...]
"""
import collections
import os
import sys

from decisions import answer, rounds_of


def summary(run):
    rounds = rounds_of(os.path.join(run, "oracle-ledger.jsonl"))
    print(f"## {run}")
    print("| round | queries | equal returns | both 0 | within 1e-6 | answered left / right / equal |")
    print("| --- | --- | --- | --- | --- | --- |")
    total = collections.Counter()
    for rid, recs in rounds.items():
        returns = [r["returns"] for r in recs if r.get("returns")]
        tied = sum(1 for a, b in returns if a == b)
        zero = sum(1 for a, b in returns if a == 0 and b == 0)
        near = sum(1 for a, b in returns if abs(a - b) <= 1e-6)
        answers = collections.Counter(a for a in map(answer, recs) if a is not None)
        total.update(queries=len(recs), tied=tied, zero=zero, near=near, **{k.lower(): v for k, v in answers.items()})
        print(f"| {rid} | {len(recs)} | {tied} | {zero} | {near} | {answers['Left']} / {answers['Right']} / {answers['Equal']} |")
    q = max(total["queries"], 1)
    print(
        f"| all | {total['queries']} | {total['tied']} ({total['tied'] / q:.2f}) | {total['zero']} | {total['near']} ({total['near'] / q:.2f}) | "
        f"{total['left']} / {total['right']} / {total['equal']} |"
    )
    print()


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for run in sys.argv[1:]:
        summary(run)

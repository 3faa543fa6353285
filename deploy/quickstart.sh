#!/usr/bin/env bash
# Set up a fresh machine and run the main job: a short ROVED run on real
# Meta-World (drawer-close-v3), all five services and one labeller replica
# on loopback; then its success curve, the oracle labels it used, and what
# PEBBLE needed for the same success in BENCHMARKS.md.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh
target/release/roved train --config deploy/quickstart.toml --fresh "$@"
target/release/roved report runs/quickstart --out runs/quickstart/report.png
echo
echo "eval success at 2.5K, 5K, ... env steps:" \
  "$(tail -n +2 runs/quickstart/metrics.csv | cut -d, -f2 | tr '\n' ' ')"
echo "ROVED's oracle labels: $(tail -n 1 runs/quickstart/metrics.csv | cut -d, -f4) of a budget of 380;" \
  "PEBBLE in BENCHMARKS.md: 762 labels in a 20K-step run, first >= 0.8 after 378-634 of them"
echo "every VLE label the router trusted, flipped or sent to the oracle: runs/quickstart/decisions.jsonl"

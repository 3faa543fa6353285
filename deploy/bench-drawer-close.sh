#!/usr/bin/env bash
# Issue 2's results: sac-gt and PEBBLE (scripted `oracle` teacher) on
# drawer-close-v3, two seeds each, at a reduced scale that fits this 2-core
# machine: 20K env steps instead of 1M; otherwise the paper's settings
# (SAC batch 512 since the fused learner engine, issue 3).
# Writes runs/bench-*/ and runs/bench-drawer-close.png. Skips runs that
# already finished (their summary.json exists), so it can be re-run after
# an interruption.
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${STEPS:-20000}
common=(--config deploy/roved.toml --set env.task=drawer-close-v3
        --set run.total_env_steps="$steps" --set actor.eval_every=2500 --set oracle.budget=2000)
for seed in 1 2; do
  for method in sac-gt pebble; do
    name="bench-$method-s$seed"
    if [ -f "runs/$name/summary.json" ]; then echo "skip $name (done)"; continue; fi
    target/release/roved train "${common[@]}" --name "$name" --fresh \
      --set run.seed="$seed" --set run.method="\"$method\"" \
      --set zenoh.base_port=$((7800 + 10 * seed)) --set zenoh.metrics_base_port=$((9800 + 10 * seed))
  done
done
target/release/roved report runs/bench-*-s1 runs/bench-*-s2 --out runs/bench-drawer-close.png

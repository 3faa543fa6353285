#!/usr/bin/env bash
# sac-gt and PEBBLE (scripted `oracle` teacher) on drawer-close-v3, two
# seeds each, at a reduced scale that fits this 2-core machine: 20K env
# steps instead of 1M; otherwise the paper's settings (SAC batch 512, as in
# the paper).
# Writes runs/$PREFIX-*/ and runs/$PREFIX-drawer-close.png. Skips runs that
# already finished (their summary.json exists), so it can be re-run after
# an interruption. METHODS (default "sac-gt pebble") picks the methods,
# PREFIX (default bench) the run names, BIN (default target/release) the
# binaries; extra arguments go to every `roved train`.
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${STEPS:-20000}
methods=${METHODS:-sac-gt pebble}
prefix=${PREFIX:-bench}
bin=${BIN:-target/release}
common=(--config deploy/roved.toml --set env.task=drawer-close-v3
        --set run.total_env_steps="$steps" --set actor.eval_every=2500 --set oracle.budget=2000)
for seed in 1 2; do
  for method in $methods; do
    name="$prefix-$method-s$seed"
    if [ -f "runs/$name/summary.json" ]; then echo "skip $name (done)"; continue; fi
    "$bin/roved" train "${common[@]}" --name "$name" --fresh \
      --set run.seed="$seed" --set run.method="\"$method\"" \
      --set zenoh.base_port=$((7800 + 10 * seed)) --set zenoh.metrics_base_port=$((9800 + 10 * seed)) "$@"
  done
done
"$bin/roved" report runs/"$prefix"-*-s1 runs/"$prefix"-*-s2 --out runs/"$prefix"-drawer-close.png

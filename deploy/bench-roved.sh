#!/usr/bin/env bash
# ROVED against PEBBLE at a reduced scale that fits this 2-core machine
# (the paper runs 1M steps; here STEPS, default 20K): each method in
# METHODS (default "pebble roved") at each oracle budget in BUDGETS
# (default 500) and seed in SEEDS (default "1 2 3") on TASK (default
# drawer-close-v3). ROVED and its ablations run one labeller replica
# (the own VLE). Writes runs/$PREFIX-<task>-<method>-b<budget>-s<seed>/;
# runs that finished (summary.json exists) are skipped, so the script can
# be re-run after an interruption. Extra arguments go to every `roved train`;
# CONFIG (default deploy/roved.toml) and BIN (default target/release) choose
# the config and the binaries.
set -euo pipefail
cd "$(dirname "$0")/.."
source deploy/bench-args.sh
steps=${STEPS:-20000}
methods=${METHODS:-pebble roved}
budgets=${BUDGETS:-500}
seeds=${SEEDS:-1 2 3}
task=${TASK:-drawer-close-v3}
prefix=${PREFIX:-rb}
bin=${BIN:-target/release}
config=${CONFIG:-deploy/roved.toml}
evals=${EVAL_EPISODES:-10}
for seed in $seeds; do
  for budget in $budgets; do
    for method in $methods; do
      name="$prefix-${task%-v3}-$method-b$budget-s$seed"
      if [ -f "runs/$name/summary.json" ]; then echo "skip $name (done)"; continue; fi
      run_args "$task" "$steps" 2500 "$evals" "$budget" "$seed" "$method" $((7800 + 10 * seed))
      "$bin/roved" train --config "$config" --name "$name" --fresh "${RUN_ARGS[@]}" "$@"
    done
  done
done

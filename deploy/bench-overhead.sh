#!/usr/bin/env bash
# The cost of a change on a PEBBLE run's env steps/s: the same run with the
# binaries in OLD_BIN and in NEW_BIN, back to back in the order old, new,
# new, old (so that a drift of the machine's speed falls on both), on an
# otherwise idle machine. Prints each run's env steps per second of wall
# time and the new/old ratio of the means.
# Usage: deploy/bench-overhead.sh OLD_BIN NEW_BIN [STEPS]
# CONFIG (default deploy/roved.toml) must be a config both binaries read.
set -euo pipefail
cd "$(dirname "$0")/.."
old=$1 new=$2 steps=${3:-10000}
config=${CONFIG:-deploy/roved.toml}
rate() { python3 -c "import json,sys; s=json.load(open(sys.argv[1])); print(s['services']['learner']['figures']['env_steps'] / s['wall_s'])" "$1"; }
declare -A sum=([old]=0 [new]=0)
i=0
for which in old new new old; do
  i=$((i + 1))
  bin=${!which}
  name="ovh-$which-$i"
  "$bin/roved" train --config "$config" --name "$name" --fresh --set run.method='"pebble"' \
    --set run.total_env_steps="$steps" --set actor.eval_every="$steps" --set run.checkpoint_every=0 \
    --set zenoh.base_port=8600 --set zenoh.metrics_base_port=8700 > /dev/null
  r=$(rate "runs/$name/summary.json")
  echo "$name ($bin): $r env steps/s"
  sum[$which]=$(python3 -c "print(${sum[$which]} + $r)")
done
python3 -c "print('new / old: %.3f' % (${sum[new]} / ${sum[old]}))"

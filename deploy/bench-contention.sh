#!/usr/bin/env bash
# How much one SAC update slows down beside a labeller-like load (recorded in
# BENCHMARKS.md): `roved-learner-bench --only sac_update` alone, then beside
# LOADS processes that each keep one core busy BUSY_MS out of every
# BUSY_MS + IDLE_MS at niceness 10 (a replica rendering the actor's frames
# as they come: about 4 ms a frame, 35-45 frames a second), alone again,
# and the ratios to the mean of the two unloaded figures.
#
#   BIN=target/release BUSY_MS=4 IDLE_MS=18 LOADS="1 2" REPS=200 ROUNDS=5 deploy/bench-contention.sh
#
# (those are the defaults). The machine should have nothing else to do.
# Extra arguments go to roved-learner-bench (e.g. --threads 1).
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${BIN:-target/release}
busy=${BUSY_MS:-4}
idle=${IDLE_MS:-18}
loads=${LOADS:-1 2}
reps=${REPS:-200}
rounds=${ROUNDS:-5}

sac_ms() {
  local out ms
  out=$("$bin/roved-learner-bench" --engines fused --only sac_update --reps "$reps" --rounds "$rounds" "$@" 2>&1) \
    || { echo "$out" >&2; echo "bench-contention: $bin/roved-learner-bench failed" >&2; exit 1; }
  ms=$(awk '$1 == "sac_update" { print $3 }' <<<"$out")
  [ -n "$ms" ] || { echo "$out" >&2; echo "bench-contention: no sac_update line in the output above" >&2; exit 1; }
  echo "$ms"
}

# A duty-cycled busy loop at niceness 10, until killed.
duty_load() {
  python3 - "$busy" "$idle" <<'EOF' &
import os, sys, time
os.nice(10)
busy, idle = float(sys.argv[1]) / 1e3, float(sys.argv[2]) / 1e3
while True:
    t = time.perf_counter()
    while time.perf_counter() - t < busy:
        pass
    time.sleep(idle)
EOF
}

pids=()
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT
first=$(sac_ms "$@")
declare -A loaded
for n in $loads; do
  pids=()
  for _ in $(seq "$n"); do duty_load; pids+=($!); done
  sleep 1
  loaded[$n]=$(sac_ms "$@")
  kill "${pids[@]}"; wait "${pids[@]}" 2>/dev/null || true
done
last=$(sac_ms "$@")
base=$(awk -v a="$first" -v b="$last" 'BEGIN { print (a + b) / 2 }')
share=$(awk -v b="$busy" -v i="$idle" 'BEGIN { printf "%.1f", 100 * b / (b + i) }')
echo "sac_update alone: $first ms, then $last ms (mean $base)"
for n in $loads; do
  awk -v n="$n" -v s="$share" -v cores="$(nproc)" -v ms="${loaded[$n]}" -v base="$base" \
    'BEGIN { printf "beside %d load(s) of %s %% of a core each (%.1f %% of the machine): %s ms, %.3f of alone\n", n, s, n * s / cores, ms, ms / base }'
done

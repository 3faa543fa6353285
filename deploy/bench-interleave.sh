#!/usr/bin/env bash
# Env steps/s of two methods measured so that both see the same machine.
# On these VMs identical runs back to back differ by up to 1.4x, more than
# the difference being measured; here the two runs take turns instead.
# Run A (METHOD_A, default roved, budget BUDGET_A) and run B (METHOD_B,
# default pebble, budget BUDGET_B) on TASK, seed SEED, STEPS env steps,
# advance SLICE env steps per turn in the order A B B A A B B A ...:
# a turn is `roved train` (fresh the first time, then --resume) stopped
# with SIGTERM once the run's metrics.csv has the evaluation row at the
# turn's last step; the learner writes a checkpoint on shutdown. A run's
# wall clock (metrics.csv's wall_s) counts only the time its processes
# ran, so deploy/interleave.py can compare the two runs interval by
# interval over the same env steps, each pair of intervals minutes apart.
# Writes runs/$PREFIX-a, runs/$PREFIX-b (the runs), runs/$PREFIX-a/turns.log
# and runs/$PREFIX-b/turns.log (one line per turn: its first and last env
# step and Unix times). Re-running after an interruption goes on from the
# turn that did not finish. Extra arguments go to every fresh start;
# EVAL_EVERY (default 2500) and EVAL_EPISODES (default 10) set the
# evaluations, whose rows end the turns.
# summary.json's figures per service (SAC s, render s, ...) count the last
# turn's processes only; its wall_s counts every turn.
set -euo pipefail
cd "$(dirname "$0")/.."
source deploy/bench-args.sh
steps=${STEPS:-20000}
slice=${SLICE:-5000}
seed=${SEED:-1}
task=${TASK:-button-press-v3}
prefix=${PREFIX:-il}
bin=${BIN:-target/release}
config=${CONFIG:-deploy/roved.toml}
every=${EVAL_EVERY:-2500}
evals=${EVAL_EPISODES:-10}
if (( slice % every != 0 || steps % slice != 0 )); then
  echo "SLICE ($slice) must be a multiple of EVAL_EVERY ($every), and STEPS ($steps) of SLICE" >&2
  exit 2
fi

# The last evaluation row's env steps in a run's metrics.csv (0 if none).
last_row() {
  local csv="runs/$1/metrics.csv"
  if [ -f "$csv" ]; then
    tail -n +2 "$csv" | tail -n 1 | cut -d, -f1 | grep -E '^[0-9]+$' || echo 0
  else
    echo 0
  fi
}

# One turn of run $1 (method $2, budget $3, base port $4) up to env step $5.
turn() {
  local name=$1 method=$2 budget=$3 port=$4 target=$5
  local from
  from=$(last_row "$name")
  if (( from >= target )); then echo "skip $name to $target (done)"; return; fi
  local args=(--config "$config" --name "$name")
  if [ -f "runs/$name/checkpoints/latest/state.json" ]; then
    args+=(--resume)
  else
    run_args "$task" "$steps" "$every" "$evals" "$budget" "$seed" "$method" "$port"
    args+=(--fresh "${RUN_ARGS[@]}" "${extra[@]}")
  fi
  local t0
  t0=$(date +%s.%N)
  "$bin/roved" train "${args[@]}" &
  local pid=$!
  if (( target < steps )); then
    while kill -0 "$pid" 2>/dev/null && (( $(last_row "$name") < target )); do sleep 1; done
    kill -TERM "$pid" 2>/dev/null || true
  fi
  local rc=0
  wait "$pid" || rc=$?
  local reached
  reached=$(last_row "$name")
  if (( reached < target )); then
    echo "$name stopped at env step $reached before $target (exit $rc); see runs/$name/logs" >&2
    exit 1
  fi
  echo "$from $reached $t0 $(date +%s.%N)" >> "runs/$name/turns.log"
}

extra=("$@")
a="$prefix-a" b="$prefix-b"
k=0
for ((target = slice; target <= steps; target += slice)); do
  if (( k % 2 == 0 )); then
    turn "$a" "${METHOD_A:-roved}" "${BUDGET_A:-380}" 7900 "$target"
    turn "$b" "${METHOD_B:-pebble}" "${BUDGET_B:-2000}" 7950 "$target"
  else
    turn "$b" "${METHOD_B:-pebble}" "${BUDGET_B:-2000}" 7950 "$target"
    turn "$a" "${METHOD_A:-roved}" "${BUDGET_A:-380}" 7900 "$target"
  fi
  k=$((k + 1))
done
echo "done: .venv/bin/python deploy/interleave.py runs/$a runs/$b"

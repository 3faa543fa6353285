#!/usr/bin/env bash
# Labeller throughput in the compose deployment with 1, 2 and 3 replicas,
# and the same runs embedded (`roved train`, every service a process on
# this machine, vle.replicas = N), back to back, with the same binaries
# (those the images were built from) and the same config:
# deploy/bench-labeller.toml (sac-gt with a small SAC, so that the actor
# outruns the labellers and the router's queue never empties). Prints one
# JSON line a run: frames passed to the learner per second of embedding
# work (first job sent to last result, the router's count) and the
# learner's env steps per second of its wall time.
#
# Usage: deploy/bench-compose.sh [--profile debug|release] [REPLICAS...]
set -euo pipefail
cd "$(dirname "$0")/.."
profile=release
if [ "${1:-}" = "--profile" ]; then profile=$2; shift 2; fi
replicas=("$@"); [ ${#replicas[@]} -gt 0 ] || replicas=(1 2 3)
bin=target/$profile
deploy/docker/build.sh --profile "$profile" >/dev/null
export ROVED_CONFIG=deploy/bench-labeller.toml ROVED_RUN=bench-labeller
export ROVED_PROMETHEUS_PORT=${ROVED_PROMETHEUS_PORT:-19091} ROVED_ZENOHD_PORT=${ROVED_ZENOHD_PORT:-17448}

report() { # SUMMARY_JSON WHERE REPLICAS
  python3 - "$@" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))["services"]
r, l = s["router"]["figures"], s["learner"]["figures"]
print(json.dumps({"where": sys.argv[2], "replicas": int(sys.argv[3]), "frames": r["frames_published"],
                  "frames_per_s": round(r["frames_published"] / max(r["embedding_busy_s"], 1e-9), 1),
                  "env_steps_per_s": round(l["env_steps"] / max(l["wall_s"], 1e-9), 1),
                  "learner_embedded": l["embedded"], "jobs_resent": r["jobs_resent"]}))
PY
}

for n in "${replicas[@]}"; do
  project=rovedbench$n
  docker-compose -p "$project" down -v >/dev/null 2>&1 || true
  docker-compose -p "$project" up -d --scale labeller="$n" >/dev/null 2>&1
  code=$(timeout 900 docker wait "$(docker-compose -p "$project" ps -q monitor)")
  [ "$code" = 0 ] || { echo "bench-compose: the compose run with $n replicas ended with $code" >&2; exit 1; }
  summary=$(mktemp)
  docker run --rm -v "${project}_runs:/runs:ro" --entrypoint cat roved:latest /runs/bench-labeller/summary.json > "$summary"
  report "$summary" compose "$n"
  rm -f "$summary"
  docker-compose -p "$project" down -v >/dev/null 2>&1

  name="bench-labeller-embedded-$n"
  $bin/roved train --config deploy/bench-labeller.toml --name "$name" --fresh --set vle.replicas="$n" >/dev/null
  report "runs/$name/summary.json" embedded "$n"
done

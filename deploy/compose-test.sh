#!/usr/bin/env bash
# The compose deployment end to end, on this machine's Docker engine:
# builds the images, brings up a tiny ROVED run (deploy/compose-test.toml)
# with 2 labeller replicas, checks through Prometheus's HTTP API that the
# oracle was queried and that both replicas embed frames, scales to 3
# replicas mid-run and kills one, crashes the oracle gateway (restarted by
# its policy), evaluates every dashboard expression against the live
# Prometheus and screenshots the console in headless Chromium, and at the end
# checks from the run volume that no frame was lost or embedded twice and
# that no query was charged twice.
# Skipped, saying so, where no Docker engine answers.
#
# Usage: deploy/compose-test.sh [--profile debug|release]
#   (the binaries of that cargo profile go into the image; default release)
set -euo pipefail
cd "$(dirname "$0")/.."
profile=release
[ "${1:-}" = "--profile" ] && profile=$2

if ! docker info >/dev/null 2>&1; then
  echo "compose-test: SKIPPED: no Docker engine answers (docker info failed)"
  exit 0
fi
command -v docker-compose >/dev/null || { echo "compose-test: docker-compose is missing (apt-get install docker-compose)" >&2; exit 1; }

deploy/docker/build.sh --profile "$profile"

project=rovedtest
export ROVED_CONFIG=deploy/compose-test.toml ROVED_RUN=compose-test
export ROVED_PROMETHEUS_PORT=${ROVED_PROMETHEUS_PORT:-19090} ROVED_ZENOHD_PORT=${ROVED_ZENOHD_PORT:-17447}
compose() { docker-compose -p "$project" "$@"; }
prom="http://127.0.0.1:$ROVED_PROMETHEUS_PORT"
# fail REASON: the containers' state and logs, then REASON last, so that the
# tail of the output (all that CI shows of a long run) names what failed.
fail() {
  echo "compose-test: FAILED: $*" >&2
  compose ps >&2 || true
  compose logs --tail=30 >&2 || true
  compose down -v >/dev/null 2>&1 || true
  echo "compose-test: FAILED: $* ($(( $(date +%s) - ${started:-$(date +%s)} )) s)" >&2
  exit 1
}
# query EXPR -> the number of series it returns, then their values (space separated)
query() {
  curl -sf --get --data-urlencode "query=$1" "$prom/api/v1/query" \
    | python3 -c 'import json,sys; r=json.load(sys.stdin)["data"]["result"]; print(len(r), *[s["value"][1] for s in r])'
}
# wait_for SECONDS DESCRIPTION COMMAND...: polls COMMAND until it succeeds
wait_for() {
  local t=$1 what=$2; shift 2
  for _ in $(seq "$t"); do "$@" >/dev/null 2>&1 && return 0; sleep 1; done
  fail "$what (waited $t s)"
}
count_at_least() { # EXPR N: EXPR returns at least N series, each > 0
  local out; out=$(query "$1") || return 1
  python3 -c 'import sys; n,*v=sys.argv[2].split(); sys.exit(not (int(n) >= int(sys.argv[1]) and all(float(x) > 0 for x in v)))' "$2" "$out"
}

# Prometheus's own checks of its config and rules, in its image.
docker run --rm --entrypoint promtool roved-prometheus:latest check config /etc/prometheus/prometheus.yml >/dev/null \
  || fail "promtool check config deploy/prometheus/prometheus.yml"

compose down -v >/dev/null 2>&1 || true
started=$(date +%s)
compose up -d --scale labeller=2 >/dev/null 2>&1 || fail "docker-compose up"

wait_for 120 "Prometheus scrapes 2 labeller replicas" count_at_least 'up{compose_service="labeller"} == 1' 2
wait_for 180 "both replicas embed frames" count_at_least 'rate(roved_labeller_frames_total[20s])' 2
wait_for 180 "the oracle answers queries" count_at_least 'sum(roved_oracle_queries_total{outcome="answered"})' 1
echo "compose-test: oracle queried, 2 replicas embedding ($(( $(date +%s) - started )) s)"

compose up -d --no-recreate --scale labeller=3 >/dev/null 2>&1 || fail "scaling to 3 labeller replicas"
wait_for 60 "Prometheus scrapes 3 labeller replicas" count_at_least 'up{compose_service="labeller"} == 1' 3
wait_for 120 "the third replica embeds frames" count_at_least 'rate(roved_labeller_frames_total[20s])' 3
victim=$(compose ps -q labeller | sed -n 1p)  # sed reads all: no SIGPIPE under pipefail
docker kill "$victim" >/dev/null
echo "compose-test: scaled to 3 replicas and killed one ($(( $(date +%s) - started )) s)"

# log_count SERVICE TEXT N: ... at least N times (a restarted container keeps its log).
log_count() { [ "$(docker logs "$(compose ps -q "$1")" 2>&1 | grep -c "$2")" -ge "$3" ]; }
# The actor's env steps in the monitor's summary.json.
actor_steps() {
  docker run --rm -v "${project}_runs:/runs:ro" --entrypoint python3 roved:latest -c \
    'import json; print(int(json.load(open("/runs/compose-test/summary.json"))["services"]["actor"]["figures"]["env_steps"]))'
}
steps_beyond() { [ "$(actor_steps)" -gt "$1" ]; }
total_steps=$(python3 -c 'import sys, tomllib; print(tomllib.load(open(sys.argv[1], "rb"))["run"]["total_env_steps"])' "$ROVED_CONFIG")
# before FAULT: fails, saying why, if the run has already ended (a fault
# after the run's end would test nothing).
before() {
  local at; at=$(actor_steps) || fail "reading the actor's steps before $1"
  [ "$at" -lt "$total_steps" ] || fail "the run ended (step $at of $total_steps) before $1: this machine outran the test (deploy/compose-test.toml paces the run by the oracle's requests_per_minute)"
}

# crash SERVICE: SIGKILL of the service's process inside its container. (A
# `docker kill` is a stop by hand, after which Docker ignores the restart
# policy; a process that dies is what the policy is for.)
crash() { docker exec "$(compose ps -q "$1")" sh -c "kill -KILL \$(pidof roved-$1)"; }

before "the oracle gateway's crash"
crash oracle
wait_for 60 "the crashed oracle gateway is restarted" log_count oracle "oracle ready" 2
echo "compose-test: crashed the oracle gateway, restarted by its policy ($(( $(date +%s) - started )) s)"
at=$(actor_steps)
wait_for 120 "steps go on after the restart" steps_beyond "$at"

# Every recording rule returns data.
returns_data() { local out; out=$(query "$1") && [ "${out%% *}" -ge 1 ]; }
for rule in $(python3 -c 'import re,sys; print(" ".join(re.findall(r"record: (\S+)", open(sys.argv[1]).read())))' deploy/prometheus/roved-rules.yml); do
  wait_for 60 "recording rule $rule returns data" returns_data "$rule"
done

# Every PromQL expression of the console and the Grafana dashboard returns
# data, and the console renders; then a screenshot of it in headless
# Chromium (docs/prometheus-console.png is one).
python3 deploy/prometheus/check-dashboards.py "$prom" --wait 120 || fail "a dashboard expression returned no data"
shot=${ROVED_CONSOLE_SCREENSHOT:-target/compose-test/console.png}
if command -v chromium >/dev/null; then
  mkdir -p "$(dirname "$shot")"
  timeout 120 chromium --headless --no-sandbox --disable-gpu --hide-scrollbars --window-size=1400,1900 \
    --virtual-time-budget=20000 --screenshot="$shot" "$prom/consoles/roved.html" >/dev/null 2>&1 || fail "headless Chromium's screenshot of the console"
  [ "$(stat -c %s "$shot")" -gt 20000 ] || fail "the console's screenshot $shot is nearly empty"
  echo "compose-test: console screenshot in $shot"
else
  echo "compose-test: no chromium here (deploy/setup.sh installs it): no screenshot of the console"
fi
[ -z "$(compose ps -q grafana 2>/dev/null)" ] || fail "grafana started without its profile"

# The learner's process crashes: its container's policy starts it again, it
# resumes from its checkpoint, and the actor, seeing a new learner, stops
# (exit 75) and is started again at the checkpoint's step.
before "the learner's crash"
crash learner
wait_for 90 "the crashed learner resumes from its checkpoint" log_count learner "a checkpoint is saved: resuming" 1
wait_for 90 "the actor stops for the new learner" log_count actor "a new learner has taken over" 1
at=$(actor_steps)
wait_for 120 "steps go on with the resumed learner" steps_beyond "$at"
echo "compose-test: crashed the learner, resumed from its checkpoint ($(( $(date +%s) - started )) s)"

# `down` and `up` again on the same volume: the run resumes.
before "down and up"
compose down >/dev/null 2>&1 || fail "docker-compose down"
compose up -d --scale labeller=2 >/dev/null 2>&1 || fail "docker-compose up again"
wait_for 120 "the learner brought up again resumes" log_count learner "a checkpoint is saved: resuming" 1
wait_for 120 "the actor brought up again reports" actor_steps
at=$(actor_steps)
wait_for 120 "steps go on after down and up" steps_beyond "$at"
echo "compose-test: down and up again, resumed ($(( $(date +%s) - started )) s)"

monitor=$(compose ps -q monitor)
code=$(timeout 600 docker wait "$monitor") || fail "the run did not end within 10 minutes"
[ "$code" = 0 ] || fail "the monitor exited with $code"
echo "compose-test: the run ended ($(( $(date +%s) - started )) s)"

# The run volume: every frame embedded once, the budget held, the files the
# monitor writes.
# Its output, a traceback included, goes into the failure's message.
files_check=$(docker run -i --rm -v "${project}_runs:/runs:ro" --entrypoint python3 roved:latest - 2>&1 <<'PY'
import json, sys, tomllib
run = "/runs/compose-test"
s = json.load(open(f"{run}/summary.json"))["services"]
def comparison(r):  # both segments, either order, with what they held when judged
    k, ret = r["key"], r.get("returns") or [None, None]
    return tuple(sorted([(json.dumps(k["left"], sort_keys=True), ret[0]), (json.dumps(k["right"], sort_keys=True), ret[1])], key=str))
ledger = [comparison(json.loads(line)) for line in open(f"{run}/oracle-ledger.jsonl")]
learner, steps = s["learner"]["figures"], tomllib.load(open("/opt/roved/deploy/compose-test.toml", "rb"))["run"]["total_env_steps"]
checks = {
    "learner finished": s["learner"]["finished"],
    "every step received": learner["received"] == steps,
    # Frames whose jobs were queued at the router when `down` stopped it
    # are lost; every other step has its embedding.
    "every frame embedded but those lost with down": learner["embedded"] + learner["embedding_missing_before_resume"] == steps
    and learner["embedding_missing"] == learner["embedding_missing_before_resume"] < steps // 20,
    # Rounds wait for the newest steps' frames (18-133 s in all, by the
    # machine's speed); a round waiting for lost frames would wait out
    # vle.drain_timeout_s and be counted.
    "no round waited for lost frames": learner["frame_wait_timeouts"] == 0,
    "no frame embedded twice": learner["embedding_duplicates"] == 0,
    "budget held": 0 < learner["oracle_used"] <= 60,
    "no comparison charged twice": len(ledger) == len(set(ledger)),
    "one ledger record per label used": len(ledger) == s["oracle"]["figures"]["oracle_used"] == learner["oracle_used"],
    "metrics.csv has the evaluations": sum(1 for _ in open(f"{run}/metrics.csv")) >= 1 + steps // 1000,
    "success.png written": open(f"{run}/success.png", "rb").read(8) == b"\x89PNG\r\n\x1a\n",
    # The summary is the monitor's since the last `up` (2 replicas).
    "labeller replicas seen": sum(1 for v in s if v not in ("learner", "actor", "router", "oracle")) >= 2,
}
bad = [k for k, ok in checks.items() if not ok]
# What every check read, so that a failure names its figures.
seen = {"learner finished": s["learner"]["finished"]}
seen.update({k: learner.get(k) for k in ("received", "embedded", "embedding_missing", "embedding_missing_before_resume", "embedding_duplicates", "frame_wait_s", "frame_wait_timeouts", "oracle_used")})
seen.update({
    "ledger records": len(ledger),
    "distinct comparisons": len(set(ledger)),
    "oracle's oracle_used": s["oracle"]["figures"].get("oracle_used"),
    "metrics.csv lines": sum(1 for _ in open(f"{run}/metrics.csv")),
    "services in the summary": sorted(s),
})
print("compose-test: run files:", "all checks pass" if not bad else f"FAILED {bad}", seen)
sys.exit(1 if bad else 0)
PY
) || fail "the run's files: $files_check"
echo "$files_check"
compose down -v >/dev/null 2>&1
echo "compose-test: passed in $(( $(date +%s) - started )) s"

#!/usr/bin/env bash
# Copies the small files of finished runs into results/<set>/<run>/, the
# record that BENCHMARKS.md's tables and plots are redrawn from (see
# results/README.md for what each file is):
#   deploy/keep-run.sh <set> runs/<name> [runs/<name> ...]
# Kept as they are: config.toml, metrics.csv, summary.json, logs/learner.log
# and, where a run has them, turns.log, proc-stat.log, vle-report.json.
# Gzipped: decisions.jsonl and oracle-ledger.jsonl (the analysis scripts
# read the .gz copy). Checkpoints, replay and ground-truth files are not
# kept. A run directory without metrics.csv, or a destination that already
# holds the run, stops the script before anything of that run is copied.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"

if [ $# -lt 2 ]; then
  echo "usage: deploy/keep-run.sh <set> runs/<name> [runs/<name> ...]" >&2
  exit 2
fi
set_name=$1
shift
case "$set_name" in
  */* | . | ..) echo "keep-run: the set is one directory name under results/, not '$set_name'" >&2; exit 2 ;;
esac

for run in "$@"; do
  run=${run%/}
  name=$(basename "$run")
  dest="$root/results/$set_name/$name"
  if [ ! -f "$run/metrics.csv" ] || [ ! -f "$run/config.toml" ]; then
    echo "keep-run: $run has no metrics.csv or config.toml; is it a run directory (runs/<name>)?" >&2
    exit 1
  fi
  if [ -e "$dest" ]; then
    echo "keep-run: $dest already exists; remove it first to keep $run again" >&2
    exit 1
  fi
  mkdir -p "$dest"
  for f in config.toml metrics.csv summary.json turns.log proc-stat.log vle-report.json; do
    if [ -f "$run/$f" ]; then cp "$run/$f" "$dest/$f"; fi
  done
  if [ -f "$run/logs/learner.log" ]; then
    mkdir -p "$dest/logs"
    cp "$run/logs/learner.log" "$dest/logs/learner.log"
  fi
  for f in decisions.jsonl oracle-ledger.jsonl; do
    if [ -f "$run/$f" ]; then gzip -9 -c "$run/$f" > "$dest/$f.gz"; fi
  done
  echo "keep-run: $run -> $dest ($(du -sh "$dest" | cut -f1))"
done

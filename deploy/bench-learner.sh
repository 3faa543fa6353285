#!/usr/bin/env bash
# The learner benchmark (recorded in BENCHMARKS.md): one SAC update, one
# reward-ensemble step and relabelling 100k transitions, timed for roved's
# fused and candle engines and for the PyTorch reference, same threads.
#
#   deploy/bench-learner.sh [--no-torch] [roved-learner-bench flags...]
#
# PyTorch is installed on first use into .venv-torch (several GB); pass
# --no-torch to time roved alone. Flags go to roved-learner-bench, e.g.
# --threads 1, --reps 30, --json bench.json.
set -euo pipefail
cd "$(dirname "$0")/.."

torch=yes
args=()
for a in "$@"; do
  case "$a" in
    --no-torch) torch=no ;;
    *) args+=("$a") ;;
  esac
done

if [ "$torch" = yes ]; then
  if ! .venv-torch/bin/python -c 'import torch' >/dev/null 2>&1; then
    echo "bench: installing the PyTorch reference into .venv-torch (once)" >&2
    python3 -m venv .venv-torch
    .venv-torch/bin/pip install -q --disable-pip-version-check -r services/learner/bench/requirements-torch.txt
  fi
  args+=(--torch .venv-torch/bin/python)
fi

if [ -x .venv/bin/python ]; then
  PYO3_PYTHON="$(.venv/bin/python -c 'import sys; print(sys._base_executable)')"
  export PYO3_PYTHON
fi
cargo build --release -q -p roved-learner --bin roved-learner-bench
exec target/release/roved-learner-bench "${args[@]}"

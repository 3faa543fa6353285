#!/usr/bin/env bash
# The test suite: installs what the tests need (Debian packages, the venv),
# checks formatting and lints, builds every service binary, then runs all
# tests, the compose deployment's included.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh --no-build
PYO3_PYTHON="$(.venv/bin/python -c 'import sys; print(sys._base_executable)')"
export PYO3_PYTHON
cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
cargo build --workspace --bins
# Bounded, so that a hung test fails with its output instead of running
# into CI's limit (the suite takes about 17 minutes here; each end-to-end
# test bounds its own waits).
timeout --kill-after=30 2400 cargo test --workspace \
  || { rc=$?; [ "$rc" -ge 124 ] && echo "test.sh: cargo test did not end within 2400 s" >&2; exit "$rc"; }
# The compose deployment end to end (skipped where no Docker engine
# answers), with the binaries just built; cold, about 22 minutes (15 of
# them building zenohd).
timeout --kill-after=30 2700 deploy/compose-test.sh --profile debug \
  || { rc=$?; [ "$rc" -ge 124 ] && echo "test.sh: compose-test.sh did not end within 2700 s" >&2; exit "$rc"; }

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
cargo test --workspace
# The compose deployment end to end (skipped where no Docker engine
# answers), with the binaries just built.
deploy/compose-test.sh --profile debug

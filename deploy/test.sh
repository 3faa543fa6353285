#!/usr/bin/env bash
# The test suite: installs what the tests need (Debian packages, the venv),
# checks formatting and lints, builds every service binary, then runs all
# tests.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh --no-build
PYO3_PYTHON="$(.venv/bin/python -c 'import sys; print(sys._base_executable)')"
export PYO3_PYTHON
cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
cargo build --workspace --bins
cargo test --workspace

#!/usr/bin/env bash
# The test suite: installs what the tests need (Debian packages, the venv),
# builds every service binary, then runs all tests.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh --no-build
PYO3_PYTHON="$(.venv/bin/python -c 'import sys; print(sys._base_executable)')"
export PYO3_PYTHON
cargo build --workspace --bins
cargo test --workspace

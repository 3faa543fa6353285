#!/usr/bin/env bash
# The test suite: installs what the tests need (Debian packages, the venv),
# checks formatting and lints, builds every service binary, then runs all
# tests, the compose deployment's included.
#
# What the compose test needs that no roved binary goes into (the base and
# runtime images: mostly downloads; zenohd: a cargo install, at nice 19) is
# made in the background from the start, so that it takes the time the
# downloads, the link steps and the tests' waits leave idle, not time of its
# own. The tests and the background build are bounded, so that a hang fails
# with its output instead of running into CI's limit (90 minutes).
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh --no-build
PYO3_PYTHON="$(.venv/bin/python -c 'import sys; print(sys._base_executable)')"
export PYO3_PYTHON

prepare_log=target/docker-prepare.log
prepare_pid=
if docker info >/dev/null 2>&1; then
  mkdir -p target
  echo "test.sh: preparing the compose test's images and zenohd in the background ($prepare_log)"
  timeout --kill-after=30 4200 deploy/docker/build.sh --prepare >"$prepare_log" 2>&1 &
  prepare_pid=$!
  # A failing step ends the script; the background build goes with it.
  trap 'kill "$prepare_pid" 2>/dev/null || true' EXIT
fi
# bounded NAME SECONDS COMMAND...: runs COMMAND, failing with a message when it
# has not ended within SECONDS.
bounded() {
  local name=$1 limit=$2; shift 2
  timeout --kill-after=30 "$limit" "$@" \
    || { local rc=$?; [ "$rc" -ge 124 ] && echo "test.sh: $name did not end within $limit s" >&2; exit "$rc"; }
}

cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
# --all-targets: the service binaries and the tests in one build, with the
# dependencies' features as the tests need them. Built alone (`--bins`), the
# binaries leave out features that only dev-dependencies turn on (getrandom's
# `std`, through proptest), and `cargo test` then compiled zenoh, candle and
# tokenizers a second time.
cargo build --workspace --all-targets
# The suite (nothing left to compile) took 11 minutes on an idle machine of
# this kind; each end-to-end test bounds its own waits.
bounded "cargo test" 2400 cargo test --workspace

# The compose deployment end to end (skipped where no Docker engine
# answers), with the binaries just built: about 5 minutes once the images'
# inputs are made.
if [ -n "$prepare_pid" ]; then
  echo "test.sh: waiting for the compose test's images and zenohd"
  wait "$prepare_pid" || { rc=$?; tail -40 "$prepare_log" >&2; echo "test.sh: deploy/docker/build.sh --prepare failed ($rc)" >&2; exit 1; }
fi
bounded "compose-test.sh" 1200 deploy/compose-test.sh --profile debug

#!/usr/bin/env bash
# Set up a fresh machine and run the main job: a short PEBBLE run on real
# Meta-World (drawer-close-v3), all five services on loopback.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/setup.sh
exec target/release/roved train --config deploy/quickstart.toml --fresh "$@"

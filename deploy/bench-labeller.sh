#!/usr/bin/env bash
# Labeller throughput: frames rendered from simulator state and
# embedded per second, for each backbone at its resolution, with 1 and 2
# replica processes at once (`roved vle throughput`; CLIP backbones with
# random paper-size weights), then inside real runs with 1 and 2 labeller
# replicas behind the router (deploy/bench-labeller.toml).
# Usage: deploy/bench-labeller.sh [FRAMES_ROVED] [FRAMES_CLIP]
set -euo pipefail
cd "$(dirname "$0")/.."
bin=target/release
roved_frames=${1:-400}
clip_frames=${2:-48}
for replicas in 1 2; do
  $bin/roved vle throughput --backbone roved --frames "$roved_frames" --replicas "$replicas"
  $bin/roved vle throughput --backbone clip-vit-b32 --frames "$clip_frames" --replicas "$replicas"
  $bin/roved vle throughput --backbone clip-rn50 --frames "$clip_frames" --replicas "$replicas"
done
for replicas in 1 2; do
  name="bench-labeller-$replicas"
  $bin/roved train --config deploy/bench-labeller.toml --name "$name" --fresh --set vle.replicas=$replicas > /dev/null
  python3 - "$name" "$replicas" <<'PY'
import json, sys
s = json.load(open(f"runs/{sys.argv[1]}/summary.json"))["services"]
r = s["router"]["figures"]
print(json.dumps({"run": sys.argv[1], "replicas": int(sys.argv[2]), "frames": r["frames_published"],
                  "embedding_busy_s": r["embedding_busy_s"],
                  "frames_per_s": r["frames_published"] / max(r["embedding_busy_s"], 1e-9),
                  "jobs_resent": r["jobs_resent"], "learner_embedded": s["learner"]["figures"]["embedded"]}))
PY
done

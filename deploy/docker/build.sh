#!/usr/bin/env bash
# Builds roved's container images on this machine, offline from any image
# registry (none can be reached here, and the engine starts with no image):
#
#   roved-base:bookworm   Debian bookworm (minbase) made by debootstrap from
#                         the Debian mirror apt uses, then `docker import`.
#   roved-runtime:<hash>  + Python 3 and the libraries MuJoCo renders with
#                         (EGL / OSMesa), and a venv with Meta-World. pip
#                         runs in a container that is given the host's CA
#                         bundle (PIP_CERT) as a read-only bind mount; the
#                         bundle is never part of an image.
#   roved:latest          + the service binaries (built on the host: there
#                         is no Rust toolchain in the image), the own VLE's
#                         weights and the run configs.
#   roved-zenohd:latest   the Zenoh router (`cargo install zenohd`, the
#                         zenoh version and features roved links).
#   roved-prometheus:latest  Debian's Prometheus with roved's scrape config,
#                         rules, alerts and console templates.
#
# Each stage is skipped when its inputs are unchanged: the base and runtime
# images are tagged by a hash of what made them, the others are Dockerfile
# builds whose layers Docker caches. A re-run with nothing changed takes
# seconds. Images hold no secret and no run data.
#
# Usage: deploy/docker/build.sh [--profile release|debug] [--prepare]
#   (after that profile's `cargo build --workspace --bins`; deploy/setup.sh
#   builds release). --prepare builds only what needs no roved binary (the
#   base and runtime images and zenohd, the last at nice 19), so that it can
#   run beside the workspace's build and tests; a later run without it finds
#   them made.
set -euo pipefail
cd "$(dirname "$0")/../.."
usage() { echo "usage: deploy/docker/build.sh [--profile release|debug] [--prepare]" >&2; exit 2; }
# --profile debug puts target/debug's binaries in the image (this
# workspace's dev profile is optimised; the test suite builds it anyway).
profile=release
prepare=false
while [ $# -gt 0 ]; do
  case "$1" in
    --profile) [ $# -ge 2 ] || usage; profile=$2; shift 2 ;;
    --prepare) prepare=true; shift ;;
    *) usage ;;
  esac
done
case "$profile" in release|debug) ;; *) usage ;; esac
root=$(pwd)
work=target/docker
mkdir -p "$work"
log() { echo "docker/build: $*"; }

mirror=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
mirror=${mirror:-http://deb.debian.org/debian}

# 1. The base image.
if ! docker image inspect roved-base:bookworm >/dev/null 2>&1; then
  command -v debootstrap >/dev/null || { apt-get update -qq; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null; }
  rootfs="$work/rootfs"
  rm -rf "$rootfs"
  log "debootstrap bookworm from $mirror"
  debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >"$work/debootstrap.log" 2>&1 \
    || { tail -20 "$work/debootstrap.log" >&2; exit 1; }
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
  tar -C "$rootfs" -c . | docker import - roved-base:bookworm >/dev/null
  rm -rf "$rootfs"
  log "imported roved-base:bookworm"
fi

# 2. The runtime image: Python, rendering libraries, the venv.
runtime_hash=$(cat deploy/docker/runtime.sh deploy/requirements.txt | sha256sum | cut -c1-12)
runtime="roved-runtime:$runtime_hash"
if ! docker image inspect "$runtime" >/dev/null 2>&1; then
  cert=${PIP_CERT:-$(pip config get global.cert 2>/dev/null || echo /etc/ssl/certs/ca-certificates.crt)}
  [ -r "$cert" ] || { echo "docker/build: the CA bundle pip needs ($cert) is not readable; set PIP_CERT" >&2; exit 1; }
  log "building $runtime (apt and pip in a container; the CA bundle $cert is mounted, not copied)"
  docker rm -f roved-runtime-build >/dev/null 2>&1 || true
  docker run --name roved-runtime-build \
    -v "$root/deploy/docker/runtime.sh:/build/runtime.sh:ro" \
    -v "$root/deploy/requirements.txt:/build/requirements.txt:ro" \
    -v "$cert:/run/pip-cert:ro" \
    roved-base:bookworm sh /build/runtime.sh
  docker commit \
    --change 'ENV PATH=/opt/roved/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV MUJOCO_GL=egl' \
    --change 'WORKDIR /opt/roved' \
    --change 'ENTRYPOINT ["/usr/bin/tini", "--"]' \
    --change 'CMD ["bash"]' \
    roved-runtime-build "$runtime" >/dev/null
  docker rm roved-runtime-build >/dev/null
  docker tag "$runtime" roved-runtime:latest
  log "committed $runtime"
fi

# 3. zenohd: the zenoh version roved links, with the features roved's
#    zenoh is built with (the workspace's Cargo.toml), not zenohd's default
#    set of every transport: the router speaks what the services speak, and
#    the build is the part of a cold image build that takes longest.
zenoh_version=$(awk '/^name = "zenoh"$/ {getline; gsub(/[^0-9.]/, ""); print; exit}' Cargo.lock)
zenoh_features=$(python3 -c 'import tomllib; d = tomllib.load(open("Cargo.toml", "rb"))["workspace"]["dependencies"]["zenoh"]; print(" ".join("zenoh/" + f for f in d["features"]))')
zenohd="$work/zenohd/bin/zenohd"
zenohd_nice=""
$prepare && zenohd_nice="nice -n 19"
zenohd_stamp="$work/zenohd/built-with"
if [ ! -x "$zenohd" ] || [ "$(cat "$zenohd_stamp" 2>/dev/null)" != "$zenoh_version $zenoh_features" ]; then
  log "cargo install zenohd $zenoh_version, features $zenoh_features (the zenoh roved links)"
  $zenohd_nice cargo install zenohd --version "$zenoh_version" --locked --no-default-features --features "$zenoh_features" \
    --root "$work/zenohd" --target-dir target/zenohd-build
  echo "$zenoh_version $zenoh_features" >"$zenohd_stamp"
fi
if $prepare; then
  log "prepared: the base and runtime images and zenohd"
  exit 0
fi

# 4. The build contexts: binaries from the host's release build, stripped
#    of debug info (pyo3 linked them against the host's Python 3.11; they
#    load the image's libpython3.11, the same ABI).
bins=(roved roved-actor roved-learner roved-router roved-oracle roved-labeller roved-vle)
for b in "${bins[@]}"; do
  [ -x "target/$profile/$b" ] || { echo "docker/build: target/$profile/$b is missing: run cargo build --workspace --bins$([ "$profile" = release ] && echo " --release")" >&2; exit 1; }
done
ctx="$work/context"
mkdir -p "$ctx/bin"
for b in "${bins[@]}"; do
  # Re-stripped only when the binary changed (another profile's counts as
  # changed), so that an unchanged build keeps Docker's cached layer.
  sum=$(sha256sum "target/$profile/$b" | cut -d' ' -f1)
  if [ ! -e "$ctx/bin/$b" ] || [ "$(cat "$work/sums/$b" 2>/dev/null)" != "$sum" ]; then
    objcopy --strip-debug "target/$profile/$b" "$ctx/bin/$b.tmp" && mv "$ctx/bin/$b.tmp" "$ctx/bin/$b"
    mkdir -p "$work/sums" && echo "$sum" >"$work/sums/$b"
  fi
done
rm -rf "$ctx/weights" "$ctx/deploy"
mkdir -p "$ctx/weights" "$ctx/deploy"
cp -a services/vle/weights/. "$ctx/weights/"
cp -a deploy/*.toml "$ctx/deploy/"

zctx="$work/context-zenohd"
mkdir -p "$zctx"
if [ ! -e "$zctx/zenohd" ] || [ "$zenohd" -nt "$zctx/zenohd" ]; then
  objcopy --strip-debug "$zenohd" "$zctx/zenohd"
fi

# 5. The images, with Docker's layer cache.
build() { # image dockerfile context
  log "docker build $1"
  # The legacy builder: this engine has no BuildKit client (buildx), and
  # nothing here needs one. Its deprecation notice goes to the log.
  DOCKER_BUILDKIT=0 docker build -q -t "$1" -f "$2" "$3" >"$work/build-${1%%:*}.log" 2>&1 \
    || { cat "$work/build-${1%%:*}.log" >&2; exit 1; }
}
build roved:latest deploy/docker/Dockerfile.roved "$ctx"
build roved-zenohd:latest deploy/docker/Dockerfile.zenohd "$zctx"
build roved-prometheus:latest deploy/docker/Dockerfile.prometheus deploy/prometheus
# Runtime images of earlier inputs, and untagged layers, go.
docker images --format '{{.Repository}}:{{.Tag}}' | grep '^roved-runtime:' | { grep -v -e ':latest$' -e ":$runtime_hash$" || true; } | xargs -r docker rmi >/dev/null
docker image prune -f >/dev/null
docker images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep '^roved' | sort

#!/usr/bin/env bash
# `make images`: build pact-train and pact-serving (docker/Dockerfile's two targets) with
# whichever engine is installed, and print their sizes.
#
# Settings (environment or make variables):
#   ENGINE      docker or podman (default: docker when its daemon answers, else podman)
#   BASE_IMAGE  the base (default: python:3.11-slim-bookworm when it is here or can be pulled,
#               else pact-base:bookworm, made by docker/base.sh from Debian's archive)
#   CA_BUNDLE   a CA bundle handed to pip as the build secret `ca` (default: pip's own, $PIP_CERT
#               or `pip config get global.cert`; none when neither is set)
#   WHEELHOUSE  a folder of wheels to install from first, e.g. a CPU torch wheel (default: pip's
#               find-links); its wheels are linked into docker/wheels/
#   TAG         the images' tag (default: latest)
set -euo pipefail
cd "$(dirname "$0")/.."
say() { echo "images: $*"; }

source docker/engine.sh
TAG=${TAG:-latest}

if [ -z "${BASE_IMAGE:-}" ]; then
  SLIM=docker.io/library/python:3.11-slim-bookworm
  if "$ENGINE" image inspect "$SLIM" >/dev/null 2>&1 || "$ENGINE" pull -q "$SLIM" >/dev/null 2>&1; then
    BASE_IMAGE=$SLIM
  else
    BASE_IMAGE=pact-base:bookworm
    say "no registry reachable for $SLIM: building on $BASE_IMAGE (docker/base.sh)"
    "$ENGINE" image inspect "$BASE_IMAGE" >/dev/null 2>&1 || docker/base.sh "$BASE_IMAGE"
  fi
fi

CA_BUNDLE=${CA_BUNDLE:-${PIP_CERT:-$(pip config get global.cert 2>/dev/null || true)}}
SECRET=()
if [ -n "$CA_BUNDLE" ]; then
  [ -s "$CA_BUNDLE" ] || { say "CA_BUNDLE $CA_BUNDLE is not a readable file" >&2; exit 2; }
  SECRET=(--secret "id=ca,src=$CA_BUNDLE")
fi

WHEELHOUSE=${WHEELHOUSE:-${PIP_FIND_LINKS:-$(pip config get global.find-links 2>/dev/null || true)}}
find docker/wheels -name '*.whl' -delete
if [ -n "$WHEELHOUSE" ] && [ -d "$WHEELHOUSE" ]; then
  for wheel in "$WHEELHOUSE"/*.whl; do
    [ -e "$wheel" ] && { ln "$wheel" docker/wheels/ 2>/dev/null || cp "$wheel" docker/wheels/; }
  done
fi

build() {  # build TARGET NAME
  say "building $2 (target $1) on $BASE_IMAGE with $ENGINE"
  "$ENGINE" build -f docker/Dockerfile --target "$1" --build-arg "BASE_IMAGE=$BASE_IMAGE" "${SECRET[@]}" \
    -t "$2:$TAG" .
}
REPLACED=()
for name in pact-train pact-serving; do
  REPLACED+=("$("$ENGINE" image inspect --format '{{.Id}}' "$name:$TAG" 2>/dev/null || true)")
done
build train pact-train
build serving pact-serving
find docker/wheels -name '*.whl' -delete
# The images these builds replaced, now untagged: pact-train's is ~2 GB, so a machine that rebuilds
# often fills its disk with them. The build cache is kept.
for old in "${REPLACED[@]}"; do
  [ "$("$ENGINE" image inspect --format '{{len .RepoTags}}' "$old" 2>/dev/null)" = 0 ] && "$ENGINE" rmi "$old" >/dev/null 2>&1 || true
done
for name in pact-train pact-serving; do
  say "$name:$TAG $("$ENGINE" image inspect --format '{{.Size}}' "$name:$TAG" | awk '{printf "%.0f MB", $1/1e6}')"
done

#!/usr/bin/env bash
# A Debian bookworm base image with Python 3.11, for hosts that reach Debian's archive but no
# image registry (no python:3.11-slim-bookworm to pull). Needs root and debootstrap.
#
#   docker/base.sh [NAME]          # default pact-base:bookworm; then make images BASE_IMAGE=NAME
#
# ENGINE (docker or podman; docker/engine.sh picks one when unset) imports it; MIRROR is the Debian
# archive. The result is the same kind of image as python:3.11-slim-bookworm: python3 with venv
# and the CA certificates, no apt caches, no documentation.
set -euo pipefail
NAME=${1:-pact-base:bookworm}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
source "$(dirname "$0")/engine.sh"

command -v debootstrap >/dev/null || { echo "base.sh: debootstrap is not installed (apt-get install debootstrap)" >&2; exit 2; }
[ "$(id -u)" = 0 ] || { echo "base.sh: debootstrap needs root" >&2; exit 2; }

ROOTFS=$(mktemp -d /tmp/pact-base.XXXXXX)
trap 'rm -rf "$ROOTFS"' EXIT
echo "base.sh: debootstrap bookworm into $ROOTFS (about 30 s on a fast mirror)"
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$ROOTFS" "$MIRROR" >"$ROOTFS.log" 2>&1 \
  || { tail -5 "$ROOTFS.log" >&2; echo "base.sh: debootstrap failed (log: $ROOTFS.log)" >&2; exit 1; }
rm -f "$ROOTFS.log"
# What an image never needs: downloaded packages, package lists, docs, manuals, translations.
rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/usr/share/doc/* \
  "$ROOTFS"/usr/share/man/* "$ROOTFS"/usr/share/info/* "$ROOTFS"/usr/share/locale/* "$ROOTFS"/var/log/*
# An imported image has no environment: PATH as Debian's (and python:3.11-slim's) images set it.
tar -C "$ROOTFS" --numeric-owner -c . | "$ENGINE" import --change 'CMD ["python3"]' \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' --change 'ENV LANG=C.UTF-8' \
  - "$NAME" >/dev/null
echo "base.sh: $NAME ($("$ENGINE" image inspect --format '{{.Size}}' "$NAME" | awk '{printf "%.0f MB", $1/1e6}'))"

# Sourced by docker/images.sh and docker/base.sh: ENGINE is docker when its daemon answers, else
# podman (a docker CLI without a daemon is common on CI machines), unless ENGINE is set.
if [ -z "${ENGINE:-}" ]; then
  if command -v docker >/dev/null && timeout 10 docker info >/dev/null 2>&1; then ENGINE=docker; else ENGINE=podman; fi
fi
command -v "$ENGINE" >/dev/null || { echo "$(basename "$0"): neither a docker daemon nor podman is here" >&2; exit 2; }
if [ "$ENGINE" = podman ] && [ -z "${CONTAINERS_CONF:-}" ]; then
  # runc, no systemd, ulimits a process without CAP_SYS_RESOURCE can set (the file says why).
  CONTAINERS_CONF=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/podman.conf
  export CONTAINERS_CONF
fi
export ENGINE

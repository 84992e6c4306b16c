#!/bin/bash
# The image that deploy/checks/test_systemd.py boots: systemd as PID 1 (a Debian 12 root made with
# debootstrap, kept as demewalk-systemd-base:bookworm once made), demewalk's venv taken from the
# demewalk image (deploy/build-image.sh) at the units' path, the user the units run as, and the
# units of deploy/systemd/ enabled as a user would enable them.
#   deploy/checks/systemd-image.sh [APP_IMAGE]      # APP_IMAGE: default demewalk:latest
set -euo pipefail
cd "$(dirname "$0")/.."
APP=${1:-demewalk:latest}
BASE=demewalk-systemd-base:bookworm
TAG=demewalk-systemd:check

if ! docker image inspect "$APP" >/dev/null 2>&1; then
  echo "systemd-image: no image $APP: run deploy/build-image.sh first" >&2
  exit 1
fi
if ! docker image inspect "$BASE" >/dev/null 2>&1; then
  t0=$SECONDS
  root=$(mktemp -d /tmp/demewalk-systemd-rootfs.XXXXXX)
  trap 'rm -rf "$root" "$root.log"' EXIT
  echo "systemd-image: making $BASE with debootstrap (Debian 12 with systemd and Python 3.11) in $root ..."
  # The same Python as the demewalk image's base, so its venv runs here unchanged.
  debootstrap --variant=minbase --include=systemd,systemd-sysv,python3,ca-certificates,procps \
    bookworm "$root" >"$root.log" 2>&1 || { echo "systemd-image: debootstrap failed; see $root.log" >&2; trap - EXIT; exit 1; }
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
  tar -C "$root" -c . | docker import - "$BASE" >/dev/null
  echo "systemd-image: $BASE made in $((SECONDS - t0)) s"
fi
t0=$SECONDS
previous=$(docker image inspect -f '{{.Id}}' "$TAG" 2>/dev/null || true)
# The classic builder (like deploy/build-image.sh): it never pulls a base it already has.
if ! env DOCKER_BUILDKIT=0 docker build --quiet -f checks/systemd.Dockerfile --build-arg "BASE=$BASE" \
    --build-arg "APP=$APP" -t "$TAG" . >/tmp/demewalk-systemd-build.log 2>&1; then
  cat /tmp/demewalk-systemd-build.log >&2
  echo "systemd-image: docker build failed (log above)" >&2
  exit 1
fi
# The image the tag named before goes once replaced (most of a GB), unless a container uses it.
if [ -n "$previous" ] && [ "$previous" != "$(docker image inspect -f '{{.Id}}' "$TAG")" ]; then
  docker rmi "$previous" >/dev/null 2>&1 || true
fi
echo "systemd-image: $TAG built in $((SECONDS - t0)) s"

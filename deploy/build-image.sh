#!/bin/bash
# Build the demewalk image with no network inside the build: the wheelhouse first (here, where
# PyPI or a local index can be reached), then `docker build` from it.
#
#   deploy/build-image.sh [--local-base] [--base IMAGE] [--tag TAG]
#
#   --base IMAGE    the base image (default python:3.11-slim): any Debian-like image with Python 3.11
#   --local-base    where no registry can be reached: make a Debian 12 base with debootstrap
#                   (once; it is kept as demewalk-base:bookworm) and build on it
#   --tag TAG       the image's name (default demewalk:latest)
#   --wheels-only   make the wheelhouse (build/wheelhouse) and stop
#
# PYTHON (default .venv/bin/python, else python3) must be a CPython 3.11, like the image's: the
# wheelhouse holds wheels for the Python that makes it.
set -euo pipefail
cd "$(dirname "$0")/.."

BASE=python:3.11-slim
TAG=demewalk:latest
LOCAL_BASE=0
WHEELS_ONLY=0
LOCAL_BASE_NAME=demewalk-base:bookworm
while [ $# -gt 0 ]; do
  case "$1" in
    --base) BASE=$2; shift 2 ;;
    --tag) TAG=$2; shift 2 ;;
    --local-base) LOCAL_BASE=1; shift ;;
    --wheels-only) WHEELS_ONLY=1; shift ;;
    *) echo "build-image: unknown option $1" >&2; exit 2 ;;
  esac
done

if [ -z "${PYTHON:-}" ]; then
  if [ -x .venv/bin/python ]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
pyver=$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [ "$pyver" != 3.11 ]; then
  echo "build-image: $PYTHON is Python $pyver; the image's wheels need a Python 3.11 (set PYTHON)" >&2
  exit 2
fi

# 1. The wheelhouse: every dependency's wheel in build/wheelhouse, demewalk's own in build/dist
# (its own layer of the image). Wheels already there are reused (--find-links), so a second run
# builds only demewalk's wheel.
t0=$SECONDS
mkdir -p build/wheelhouse
rm -rf build/dist build/wheelhouse/demewalk-*.whl
# setuptools' warnings about data folders are noise here: the log is shown only on a failure.
# SOURCE_DATE_EPOCH: the wheel's own entries get a fixed time, so the same code makes the same wheel
# byte for byte, and a rebuild reuses demewalk's layer (and the compiled kernels') too.
if ! SOURCE_DATE_EPOCH=946684800 "$PYTHON" -m pip wheel --quiet --wheel-dir build/wheelhouse --find-links build/wheelhouse . \
    >build/wheelhouse.log 2>&1; then
  grep -v "WARNING: Location" build/wheelhouse.log >&2
  echo "build-image: pip wheel failed (log above, and in build/wheelhouse.log)" >&2
  exit 1
fi
mkdir build/dist
mv build/wheelhouse/demewalk-*.whl build/dist/
# pip writes the reused wheels again, and the classic builder's cache key of a COPY counts file
# times: one fixed time lets a rebuild reuse the dependencies' layer while their wheels are the same.
touch -m -d "2000-01-01 00:00:00 UTC" build/wheelhouse build/wheelhouse/*.whl build/dist build/dist/*.whl
echo "build-image: wheels in build/wheelhouse and build/dist: $(ls build/wheelhouse | wc -l) + 1, $(du -sh build/wheelhouse | cut -f1), $((SECONDS - t0)) s"
[ "$WHEELS_ONLY" = 1 ] && exit 0

# 2. The base image, made here when asked to.
if [ "$LOCAL_BASE" = 1 ]; then
  BASE=$LOCAL_BASE_NAME
  if ! docker image inspect "$BASE" >/dev/null 2>&1; then
    t0=$SECONDS
    root=$(mktemp -d /tmp/demewalk-rootfs.XXXXXX)
    trap 'rm -rf "$root"' EXIT
    echo "build-image: making $BASE with debootstrap (Debian 12, Python 3.11) in $root ..."
    debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
      bookworm "$root" >"$root.log" 2>&1 || { echo "build-image: debootstrap failed; see $root.log" >&2; exit 1; }
    # The package cache and lists are of no use in the image.
    rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
    tar -C "$root" -c . | docker import - "$BASE" >/dev/null
    rm -rf "$root" "$root.log"
    trap - EXIT
    echo "build-image: $BASE made in $((SECONDS - t0)) s"
  fi
fi

# 3. The image. The classic builder never pulls a base it already has, and its context is only
# what .dockerignore lets through (the wheels and the entrypoint). The build stage is tagged too
# (TAG's name with :build-stage): its layers are the cache of the next build, which an untagged
# stage image would lose to the first `docker image prune`.
t0=$SECONDS
build=(env DOCKER_BUILDKIT=0 docker build --quiet -f deploy/Dockerfile --build-arg "BASE=$BASE")
# The images these tags named before are removed once replaced (each is most of a GB); one still
# in use (a container, or another image built on it) stays.
previous=$(docker image inspect -f '{{.Id}}' "${TAG%:*}:build-stage" "$TAG" 2>/dev/null || true)
# The builder's output (and its notice that the classic builder is deprecated) only on a failure.
for target in build image; do
  if [ "$target" = build ]; then args=(--target build -t "${TAG%:*}:build-stage"); else args=(-t "$TAG"); fi
  if ! "${build[@]}" "${args[@]}" . >build/docker-build.log 2>&1; then
    cat build/docker-build.log >&2
    echo "build-image: docker build failed (log above, and in build/docker-build.log)" >&2
    exit 1
  fi
done
current=$(docker image inspect -f '{{.Id}}' "${TAG%:*}:build-stage" "$TAG")
for id in $previous; do
  case "$current" in *"$id"*) ;; *) docker rmi "$id" >/dev/null 2>&1 || true ;; esac
done
size=$(docker image inspect -f '{{.Size}}' "$TAG")
echo "build-image: $TAG on $BASE built in $((SECONDS - t0)) s, $((size / 1000000)) MB"

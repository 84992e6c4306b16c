#!/bin/bash
# CI's part for the deployments (.ci/run calls it after `make test`): install what the checks
# need from Debian's packages, then `make deploy-check` (it starts dockerd itself).
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
command -v dockerd >/dev/null || need+=(docker.io)
# Compose v1 is Debian 12's docker-compose; v2 comes from Debian 13 (make deploy-check runs deploy/get-compose-v2.sh).
command -v docker-compose >/dev/null || need+=(docker-compose)
command -v dpkg-deb >/dev/null && [ -r /usr/share/keyrings/debian-archive-keyring.gpg ] || need+=(dpkg debian-archive-keyring)
command -v debootstrap >/dev/null || need+=(debootstrap)
command -v slurmctld >/dev/null || need+=(slurm-wlm)
command -v systemd-analyze >/dev/null || need+=(systemd)
if [ ${#need[@]} -gt 0 ]; then
  if ! command -v apt-get >/dev/null; then
    echo "deploy/ci.sh: missing ${need[*]} and no apt-get to install them" >&2
    exit 1
  fi
  echo "deploy/ci.sh: installing ${need[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
make deploy-check

#!/bin/bash
# CI's part for the deployments (.ci/run calls it after `make test`): install what the checks
# need from Debian's packages, then `make deploy-check` (it starts dockerd itself).
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
command -v dockerd >/dev/null || need+=(docker.io)
command -v docker-compose >/dev/null || docker compose version >/dev/null 2>&1 || need+=(docker-compose)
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

#!/bin/sh
# The image's entrypoint: `demewalk ARGS`, except that a master refuses to start when its database
# directory is not a mounted volume (its run would vanish with the container) or is read-only.
# DEMEWALK_DATA names that directory (default /data); DEMEWALK_DATA_CHECK=0 skips the check.
set -eu
if [ "${1:-}" = master ] && [ "${DEMEWALK_DATA_CHECK:-1}" != 0 ]; then
  data=${DEMEWALK_DATA:-/data}
  if ! mountpoint -q "$data"; then
    echo "demewalk: $data is not a mounted volume: the run would be lost with the container (mount one there, e.g. -v demewalk-data:$data)" >&2
    exit 2
  fi
  if ! [ -w "$data" ]; then
    echo "demewalk: $data is read-only: the master cannot write its database there (mount it read-write)" >&2
    exit 2
  fi
fi
exec demewalk "$@"

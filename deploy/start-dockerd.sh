#!/bin/bash
# Make sure a Docker daemon answers: use the running one, or start dockerd here (CI and machines
# without systemd as PID 1), then wait for its socket. One line and exit 1 when it cannot.
#   deploy/start-dockerd.sh [TIMEOUT_S]
set -uo pipefail
TIMEOUT=${1:-60}
LOG=${DOCKERD_LOG:-/tmp/dockerd.log}

if docker info >/dev/null 2>&1; then
  exit 0
fi
if ! command -v dockerd >/dev/null; then
  echo "start-dockerd: no dockerd on PATH (apt-get install docker.io)" >&2
  exit 1
fi
if [ "$(id -u)" != 0 ]; then
  echo "start-dockerd: no Docker daemon answers, and only root can start one" >&2
  exit 1
fi
# A socket or pid file left by a daemon that died makes the new one refuse to start.
if [ -f /var/run/docker.pid ] && ! kill -0 "$(cat /var/run/docker.pid)" 2>/dev/null; then
  rm -f /var/run/docker.pid /var/run/docker.sock
fi
# setsid: the daemon outlives this script and the shell that ran it, and no terminal's signals reach it.
setsid dockerd >"$LOG" 2>&1 </dev/null &
PID=$!
for _ in $(seq "$((TIMEOUT * 4))"); do
  if docker info >/dev/null 2>&1; then
    echo "start-dockerd: dockerd (pid $PID) is up; its log is $LOG"
    exit 0
  fi
  if ! kill -0 "$PID" 2>/dev/null; then
    echo "start-dockerd: dockerd exited at start: $(grep -m1 -iE 'level=(fatal|error)|failed' "$LOG" || tail -n1 "$LOG")" >&2
    exit 1
  fi
  sleep 0.25
done
echo "start-dockerd: dockerd (pid $PID) did not answer within ${TIMEOUT} s; see $LOG" >&2
exit 1

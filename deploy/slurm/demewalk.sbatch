#!/bin/bash
# demewalk on a Slurm allocation: router and master on the first node, workers on every node.
#   sbatch --nodes=8 deploy/slurm/demewalk.sbatch
# Needs the checkout with its .venv (make test) on a shared filesystem. Set in the environment
# sbatch passes on (defaults in brackets):
#   DEMEWALK              the demewalk command [$PWD/.venv/bin/demewalk]
#   DEMEWALK_DB           the run's database, on a shared, writable filesystem [$PWD/runs/demewalk.db]
#   DEMEWALK_PORT         the router's port on the first node [7447]
#   DEMEWALK_GENERATIONS  the run's target generation [5000]
#   DEMEWALK_MASTER_ARGS  more master options, e.g. "--set seed=7" (split on spaces) []
# The same command resumes a cancelled or timed-out run; scancel (SIGTERM) stops it cleanly.
#SBATCH --job-name=demewalk
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=1
#SBATCH --exclusive
#SBATCH --time=24:00:00
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
DEMEWALK="${DEMEWALK:-$PWD/.venv/bin/demewalk}"
DB="${DEMEWALK_DB:-$PWD/runs/demewalk.db}"
GENERATIONS="${DEMEWALK_GENERATIONS:-5000}"
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
PORT="${DEMEWALK_PORT:-7447}"

# The database's directory must already be there and writable: a missing one is most often a
# shared filesystem that is not mounted on this node, and a run started in a directory made here
# would be lost. Checked before any step starts, so nothing is created.
DATA=$(dirname "$DB")
if [ ! -d "$DATA" ]; then
  echo "demewalk.sbatch: $DATA does not exist (is its filesystem mounted on $HEAD?); nothing started" >&2
  exit 2
fi
if [ ! -w "$DATA" ] || ! touch "$DATA/.demewalk-write-test" 2>/dev/null; then
  echo "demewalk.sbatch: $DATA is not writable (read-only?); nothing started" >&2
  exit 2
fi
rm -f "$DATA/.demewalk-write-test"

# Router and master are light: one CPU each (--exact), shared with the workers' step (--overlap).
srun --nodes=1 --ntasks=1 -w "$HEAD" --exact --overlap "$DEMEWALK" router --listen "tcp/0.0.0.0:$PORT" &
sleep 2  # not needed for correctness: master and workers retry until the router is up
# shellcheck disable=SC2086  # DEMEWALK_MASTER_ARGS is a list of options
srun --nodes=1 --ntasks=1 -w "$HEAD" --exact --overlap "$DEMEWALK" master --db "$DB" \
  --connect "tcp/$HEAD:$PORT" --generations "$GENERATIONS" ${DEMEWALK_MASTER_ARGS:-} &
MASTER=$!
# One worker per node, one evaluating process per core on it: no --exact, so the step gets every
# CPU of each node (with --exact it would get one CPU per task and its processes would share it).
srun --nodes="$SLURM_JOB_NUM_NODES" --ntasks-per-node=1 "$DEMEWALK" worker \
  --connect "tcp/$HEAD:$PORT" &
wait "$MASTER"

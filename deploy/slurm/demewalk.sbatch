#!/bin/bash
# demewalk on a Slurm allocation: router and master on the first node, workers on every node.
#   sbatch --nodes=8 deploy/slurm/demewalk.sbatch
# Needs the checkout with its .venv (make test) on a shared filesystem; DB is kept in the checkout.
#SBATCH --job-name=demewalk
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=1
#SBATCH --exclusive
#SBATCH --time=24:00:00
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
DEMEWALK="${DEMEWALK:-$PWD/.venv/bin/demewalk}"
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
PORT=7447
mkdir -p runs

# Router and master are light: one CPU each (--exact), shared with the workers' step (--overlap).
srun --nodes=1 --ntasks=1 -w "$HEAD" --exact --overlap "$DEMEWALK" router --listen "tcp/0.0.0.0:$PORT" &
sleep 2  # not needed for correctness: master and workers retry until the router is up
srun --nodes=1 --ntasks=1 -w "$HEAD" --exact --overlap "$DEMEWALK" master --db runs/demewalk.db \
  --connect "tcp/$HEAD:$PORT" --generations 5000 &
MASTER=$!
# One worker per node, one evaluating process per core on it: no --exact, so the step gets every
# CPU of each node (with --exact it would get one CPU per task and its processes would share it).
srun --nodes="$SLURM_JOB_NUM_NODES" --ntasks-per-node=1 "$DEMEWALK" worker \
  --connect "tcp/$HEAD:$PORT" &
wait "$MASTER"

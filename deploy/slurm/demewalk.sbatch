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

srun --nodes=1 --ntasks=1 -w "$HEAD" --exact "$DEMEWALK" router --listen "tcp/0.0.0.0:$PORT" &
sleep 2
srun --nodes=1 --ntasks=1 -w "$HEAD" --exact "$DEMEWALK" master --db runs/demewalk.db \
  --connect "tcp/$HEAD:$PORT" --generations 5000 &
MASTER=$!
# One worker per node, one evaluating process per core on it.
srun --nodes="$SLURM_JOB_NUM_NODES" --ntasks-per-node=1 --exact "$DEMEWALK" worker \
  --connect "tcp/$HEAD:$PORT" &
wait "$MASTER"

#!/bin/sh
# The run that evolves walker-robust (issue 28), for the lead to start once the cores are free:
#
#   sh docs/walker-robust.sh            # from the checkout, with .venv installed (make .venv/.installed)
#
# Its levers, each from a measurement in docs/results.md ("A walker for any floor and any distance"):
# - --seed-from walker: the shipped walker founds deme 18 (with 29 mutants of it), so the run starts
#   where ladder-r6 ended instead of 705 generations before it.
# - trial.friction_min/max = 0.35 / 2.2: every trial draws its floor's combined friction from a range
#   a little wider than the targets' {0.4 ... 2.0}; the walker survives the task in 5 % of held-out
#   conditions (seed 555) at 0.4 and 20 % at 2.0, and 85-100 % from 0.7 to 1.25.
# - evolution.grow_to_middle_steps = 31: the walk grows by two full steps (six demes) each time the top
#   deme is settled (master/growth.py), from the paper's 3 middle steps (19 demes) to 31 (9.6 m, 103
#   demes), the distance target. The walker walks 5 middle steps in 50 % of held-out conditions, 7 in
#   10 % and 11 or more in none: a longer walk must be selected for, one short stage at a time.
# - a seed of its own, and everything else the paper's task (payload and latency are not drawn: no
#   target asks for them, and each would make the friction harder to learn).
#
# Every growth ends the engine at a generation boundary (the workers hold the old config's digest);
# `demewalk run` then opens the run again under the grown config, which the store holds, and goes on
# by itself. 14 growths take the walk to 31 steps. Archive and commit every 30 minutes (issue 28's
# rule): demewalk archive runs/walker-robust.db --out runs/walker-robust.dwa
#
# Its cost, measured on a three-generation trial and estimated from it: docs/results.md, "The run, and
# its cost" (6-29 hours on both cores with nothing else on them). Then export the best of the top deme
#   demewalk export runs/walker-robust.db --run walker-robust --deme 102 --out common/data/walker-robust.json
# (choosing it on held-out conditions of another seed than 555, as the walker was), and check the targets with
#   demewalk robustness measure --genome walker-robust --mu 0.4,0.5,0.7,1.0,1.25,1.6,2.0 \
#       --steps 31 --out docs/robustness.json

DB=runs/walker-robust.db
GENERATIONS=${GENERATIONS:-3000}
exec nice -n 10 .venv/bin/demewalk run --db "$DB" --run walker-robust --seed-from walker --generations "$GENERATIONS" \
    --processes 2 --set seed=20261228 --set trial.friction_min=0.35 --set trial.friction_max=2.2 \
    --set evolution.grow_to_middle_steps=31

# Laid over compose.yaml by deploy/checks/test_compose.py: a short, cheap run of a known seed (the
# same --set list as the single-process reference it is compared with), every genome kept.
services:
  master:
    command: ["master", "--db", "/data/demewalk.db", "--connect", "tcp/router:7447",
              "--generations", "${DW_CHECK_GENERATIONS:-8}",
              "--set", "evolution.deme_size=20", "--set", "evolution.max_alive=20", "--set", "trial.n_trials=2",
              "--set", "seed=4242",
              "--set", "evolution.genome_retention=all"]

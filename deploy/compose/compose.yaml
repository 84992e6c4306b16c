# A demewalk cluster on one Docker host: a Zenoh router, one master, N workers, all of one image
# (deploy/build-image.sh makes it; the router is `demewalk router`, so no registry is needed).
#   deploy/build-image.sh --local-base        # or without --local-base where python:3.11-slim pulls
#   docker-compose -f deploy/compose/compose.yaml up -d --scale worker=8     # Compose v1
#   docker compose -f deploy/compose/compose.yaml up -d --scale worker=8     # Compose v2
#   demewalk status --connect tcp/127.0.0.1:7447                             # from the host
# DEMEWALK_PORT (default 7447) is the router's port on the host, for workers and status clients
# outside. Written to the part of the Compose spec that v1 (docker-compose 1.29) and v2 share.
services:
  router:
    image: demewalk:latest
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "${DEMEWALK_PORT:-7447}:7447"
    restart: unless-stopped

  master:
    image: demewalk:latest
    build: { context: ../.., dockerfile: deploy/Dockerfile }
    command: ["master", "--db", "/data/demewalk.db", "--connect", "tcp/router:7447", "--generations", "5000"]
    volumes:
      - demewalk-data:/data
    depends_on: [router]
    # A finished run exits 0 and stays down; a crash is restarted and resumes from the volume.
    restart: on-failure
    # SIGTERM (docker stop) is a clean stop of the master; give a generation's commit time to end.
    stop_grace_period: 30s

  worker:
    image: demewalk:latest
    command: ["worker", "--connect", "tcp/router:7447", "--processes", "1"]
    depends_on: [router]
    restart: unless-stopped

  status:
    image: demewalk:latest
    command: ["status", "--connect", "tcp/router:7447"]
    depends_on: [router]
    profiles: ["tools"]

volumes:
  demewalk-data:

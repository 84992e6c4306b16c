# A demewalk cluster on one Docker host (or a Swarm): a Zenoh router, one master, N workers.
#   docker compose -f deploy/compose/compose.yaml up -d --scale worker=8
#   docker compose -f deploy/compose/compose.yaml run --rm status
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ../zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
    restart: unless-stopped

  master:
    image: demewalk:latest
    build: { context: ../.., dockerfile: deploy/Dockerfile }
    command: ["master", "--db", "/data/demewalk.db", "--connect", "tcp/router:7447", "--generations", "5000"]
    volumes:
      - demewalk-data:/data
    depends_on: [router]
    restart: unless-stopped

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

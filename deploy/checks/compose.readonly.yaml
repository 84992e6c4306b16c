# Laid over compose.yaml by deploy/checks/test_compose.py: the master's volume mounted read-only.
services:
  master:
    volumes:
      - demewalk-data:/data:ro

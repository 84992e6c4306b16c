# Image for the demewalk master and workers (the router uses the official eclipse/zenoh image).
# Build from the checkout:  docker build -f deploy/Dockerfile -t demewalk:latest .
FROM python:3.11-slim
WORKDIR /opt/demewalk
COPY pyproject.toml README.md ./
COPY common ./common
COPY master ./master
COPY worker ./worker
COPY urdf ./urdf
# Editable, so the packages run from /opt/demewalk: common/config/world.py finds the robot at
# <checkout>/urdf/dexter.urdf, which a plain `pip install .` would look for inside site-packages.
RUN pip install --no-cache-dir -e .
# numba compiles the actuator kernel on first use; a writable cache keeps later starts fast.
ENV NUMBA_CACHE_DIR=/tmp/numba-cache
ENTRYPOINT ["demewalk"]

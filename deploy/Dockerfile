# Image for the demewalk master and workers (the router uses the official eclipse/zenoh image).
# Build from the checkout:  docker build -f deploy/Dockerfile -t demewalk:latest .
# Two stages: the first builds the wheel from the sources; the second installs that wheel alone,
# data files included (the robot, the balancer, the dashboard), and keeps no source tree.
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY common ./common
COPY master ./master
COPY worker ./worker
COPY urdf ./urdf
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /dist .

FROM python:3.11-slim
COPY --from=build /dist /dist
RUN pip install --no-cache-dir /dist/*.whl && rm -rf /dist
# numba compiles the actuator kernel on first use; a writable cache keeps later starts fast.
ENV NUMBA_CACHE_DIR=/tmp/numba-cache
WORKDIR /opt/demewalk
ENTRYPOINT ["demewalk"]

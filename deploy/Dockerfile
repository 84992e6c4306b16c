# Image for the demewalk router, master and workers, built with no network access: demewalk and
# every dependency come from a wheelhouse made beforehand on the host (deploy/build-image.sh does
# both steps). BASE is any Debian-like image with Python 3.11 and its venv module:
#   deploy/build-image.sh                                 # python:3.11-slim, if it can be pulled
#   deploy/build-image.sh --local-base                    # a Debian 12 base made with debootstrap
#   docker build -f deploy/Dockerfile --build-arg BASE=NAME -t demewalk:latest .
# Two stages: the first installs the wheels into a venv; the second copies the venv alone, so the
# wheelhouse never becomes a layer of the image.
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
# The dependencies first, demewalk's own wheel after: a rebuild after a change of demewalk alone
# reuses the dependencies' layer. --no-index: nothing is fetched, so a missing wheel fails here.
COPY build/wheelhouse /wheelhouse
RUN python3 -m venv /opt/demewalk/venv \
 && /opt/demewalk/venv/bin/pip install --no-cache-dir --no-index --find-links /wheelhouse /wheelhouse/*.whl
COPY build/dist /dist
RUN /opt/demewalk/venv/bin/pip install --no-cache-dir --no-index --no-deps /dist/demewalk-*.whl \
 && /opt/demewalk/venv/bin/demewalk --help >/dev/null
# numba compiles the kernels on first use, some 20 s of CPU in every new container; a tiny run here
# compiles them once into a cache that the image keeps. A machine of another CPU model misses it
# and compiles as before (numba keys its cache on the CPU).
RUN NUMBA_CACHE_DIR=/opt/demewalk/numba-cache /opt/demewalk/venv/bin/demewalk run --single-process \
      --db /tmp/warm-up.db --generations 1 --set evolution.deme_size=2 --set evolution.max_alive=2 \
      --set trial.n_trials=1 >/dev/null \
 && rm -f /tmp/warm-up.db*

FROM ${BASE}
COPY --from=build /opt/demewalk/venv /opt/demewalk/venv
COPY deploy/entrypoint.sh /usr/local/bin/demewalk-entrypoint
COPY --from=build /opt/demewalk/numba-cache /opt/demewalk/numba-cache
ENV PATH=/opt/demewalk/venv/bin:$PATH
# The compiled kernels (numba needs its cache directory writable, as it is for the image's root).
ENV NUMBA_CACHE_DIR=/opt/demewalk/numba-cache
WORKDIR /opt/demewalk
ENTRYPOINT ["demewalk-entrypoint"]

# What deploy/checks/test_systemd.py boots (deploy/checks/systemd-image.sh builds it; its context
# is deploy/): a Debian 12 root whose PID 1 is systemd, demewalk's venv from the demewalk image at
# the path the units name, the user they run as, and the units of deploy/systemd/ installed and
# enabled as deploy/README.md tells a user to. The check's short run is a drop-in of the master's.
ARG BASE=demewalk-systemd-base:bookworm
ARG APP=demewalk:latest
FROM ${APP} AS app

FROM ${BASE}
# The venv's scripts name /opt/demewalk/venv (where the image made it); the units name .venv. The
# units' user is made as Debian's adduser --system makes one: no home, so the units must bring every
# directory they write (the database's, numba's cache).
COPY --from=app /opt/demewalk/venv /opt/demewalk/venv
RUN ln -s venv /opt/demewalk/.venv \
 && adduser --system --group --no-create-home --home /nonexistent demewalk
# The kernels the image compiled (deploy/Dockerfile), where the units' NUMBA_CACHE_DIR is: as on a
# machine where the units ran before. The empty directory works too, only some 20 s of CPU slower.
COPY --from=app --chown=demewalk:demewalk /opt/demewalk/numba-cache /var/cache/demewalk/numba
COPY systemd/*.service /etc/systemd/system/
COPY checks/systemd-check.conf /etc/systemd/system/demewalk-master.service.d/check.conf
# The worker's instance is the router's host: here the same container.
RUN systemctl enable demewalk-router.service demewalk-master.service demewalk-worker@127.0.0.1.service
ENV container=docker
# systemd halts on SIGRTMIN+3 (docker stop), not on SIGTERM.
STOPSIGNAL SIGRTMIN+3
CMD ["/sbin/init"]

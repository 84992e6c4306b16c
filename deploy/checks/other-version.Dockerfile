# A demewalk image "of another version" for deploy/checks/test_compose.py: the same code with a
# robot of another digest (a comment added to the URDF, its SHA-256 file rewritten to match), as a
# release that changed the robot would ship. Its workers must be refused; the run goes on.
FROM demewalk:latest
RUN cd /opt/demewalk/venv/lib/python3.*/site-packages/demewalk/urdf \
 && echo '<!-- another version of the robot -->' >> dexter.urdf \
 && sha256sum dexter.urdf > dexter.urdf.sha256

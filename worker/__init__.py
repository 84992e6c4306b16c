"""The evaluating side. PyBullet is imported here first, with its build-time banner kept off the screen."""

from demewalk.common.cstdout import quiet_c_output

with quiet_c_output():
    import pybullet  # noqa: F401  (imported first, so that its banner on stderr goes to /dev/null)

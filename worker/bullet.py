"""PyBullet, imported with its build-time banner kept off the screen: the worker's modules import it from here.

Importing pybullet prints a build-time line on the C stderr. The first import in a process is
the one that prints it, so every module of this package that uses PyBullet takes it from here
(world, render, foot_slip and, after world or trial, the compiled loop's bindings). The package
itself (worker/__init__.py) does not import it: a master command that never simulates, or
simulates only later, loads no PyBullet at import (worker/simulate.py).
"""

from demewalk.common.cstdout import quiet_c_output

with quiet_c_output():
    import pybullet as pb
    import pybullet_data
    from pybullet_utils.bullet_client import BulletClient

__all__ = ["BulletClient", "pb", "pybullet_data"]

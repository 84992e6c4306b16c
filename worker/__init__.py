"""The evaluating side. PyBullet is not imported here but where it is used (worker/bullet.py), so that
importing this package, as the master does for worker/simulate.py, loads no physics."""

"""The robot: dexter.urdf, its digest, and make_dexter.py that writes both (found through common/resources.py)."""

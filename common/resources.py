"""The data files that travel inside the package, found through importlib.resources.

Every reader of a shipped file takes its path from here, so that a built wheel, an editable install
and the checkout all find the same file: each file lives in the package that owns it and the wheel
carries it as package data (pyproject.toml, [tool.setuptools.package-data]).

    urdf/dexter.urdf                 the robot, written by urdf/make_dexter.py
    urdf/dexter.urdf.sha256          its SHA-256, written beside it: the robot the default config names
    common/data/balancer.json        the pre-evolved balance network (`demewalk balance evolve`)
    common/data/balancer.meta.json   how that network was made
    common/data/walker.json          the shipped walker, a controller exported from the ladder run ladder-r6
    common/data/walker-robust.json   the walker for any floor and any distance (issue 28), once evolved
    master/dashboard/static/*        the dashboard's page, script and style
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

# Imported under a name of its own, so that this module reads the same whatever the package is
# installed as.
import demewalk.urdf as _robot_package

#: This module's own package (common), the owner of data/.
_HERE = __name__.rpartition(".")[0]


def data_file(package: str, *parts: str) -> Path:
    """The path on disk of the data file `parts` (path components) inside `package` (dotted name).

    A path, not a stream: PyBullet loads the robot by file name. Wheels install unpacked, so the
    file is an ordinary one; a package imported from a zip archive has no such path.
    """
    found = resources.files(package).joinpath(*parts)
    if not isinstance(found, Path):
        raise RuntimeError(f"{package} is not installed as files on disk, so {'/'.join(parts)} has no path")
    return found


#: The robot shipped with the package.
ROBOT_FILE = data_file(_robot_package.__name__, "dexter.urdf")
#: Its SHA-256 (`sha256sum` format), written by urdf/make_dexter.py together with the robot.
ROBOT_SHA256_FILE = data_file(_robot_package.__name__, "dexter.urdf.sha256")
#: The shipped pre-evolved balance network; its provenance is beside it (.meta.json).
BALANCER_FILE = data_file(_HERE, "data", "balancer.json")
#: The shipped walker: deme 18's best of the ladder run `ladder-r6` (runs/README.md), exported with
#: its config, run, generation and archive (`demewalk export`); the command line calls it 'walker'.
WALKER_FILE = data_file(_HERE, "data", "walker.json")
#: The walker for any floor and any distance (issue 28), evolved from the shipped one by the run that
#: docs/walker-robust.sh starts; the command line calls it 'walker-robust'. Not shipped until that
#: run has met the issue's targets, and until then naming it is a one-line error (named_controller).
WALKER_ROBUST_FILE = data_file(_HERE, "data", "walker-robust.json")

#: The names a command accepts for a shipped controller, wherever it asks for a controller file
#: (--genome, --controller, --seed-from), and the file each means.
CONTROLLER_NAMES: dict[str, Path] = {"walker": WALKER_FILE, "walker-robust": WALKER_ROBUST_FILE}


class MissingControllerError(FileNotFoundError):
    """A shipped controller's name whose file is not (yet) in the package."""


def named_controller(name: str) -> Path | None:
    """The file of a shipped controller's name, None if `name` is no such name (so it is a path).

    Raises MissingControllerError, one line saying what the name is for, if the file is not shipped.
    """
    path = CONTROLLER_NAMES.get(name)
    if path is not None and not path.is_file():
        raise MissingControllerError(
            f"{name!r} is not shipped yet: {path.name} does not exist in common/data (issue 28: it is "
            f"exported from the run that docs/walker-robust.sh starts, once it meets its targets)"
        )
    return path


def dashboard_file(name: str) -> Path:
    """One of the dashboard's static files (index.html, dashboard.js, dashboard.css)."""
    return data_file("demewalk.master.dashboard", "static", name)

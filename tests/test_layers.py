"""The ground floor stays the ground floor: nothing in common/ imports master/ or worker/, and no
module of common/ needs another to be imported before it (no import circle inside common/). The
master simulates through one door: it imports worker/ only as worker/simulate.py, at the top of
its files (and the worker's command line and stand-ins where master/cli.py and bench_scale.py say),
and importing its command line loads no physics.

Every module of common/ is read as source (ast), so an import inside a function or under
TYPE_CHECKING counts as much as one at the top.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
UPPER = ("master", "worker")
#: The name the packages are installed (and imported) under.
TOP = "demewalk"


def _package(module: str) -> str:
    """The repository folder a module name belongs to: 'demewalk.worker.trial' -> 'worker'."""
    parts = module.split(".")
    return parts[1] if parts[0] == TOP and len(parts) > 1 else parts[0]


def upward_imports(source: str, filename: str = "<source>") -> list[tuple[int, str]]:
    """(line, module) of every import of an UPPER package in a module's source."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found += [(node.lineno, n) for n in names if _package(n) in UPPER]
    return sorted(found)


#: The worker modules master/ may import besides the door, and which of its files does: the worker's
#: own commands, mounted on `demewalk` (master/cli.py), and the stand-in workers of a replay that
#: simulates nothing (master/bench_scale.py).
DOOR = f"{TOP}.worker.simulate"
SIDE_IMPORTS = {("master/cli.py", f"{TOP}.worker.cli"), ("master/bench_scale.py", f"{TOP}.worker.stand_in")}


def worker_imports(source: str, filename: str = "<source>") -> list[tuple[int, str, bool]]:
    """(line, module, at the top) of every worker module a master module's source imports;
    `from demewalk.worker import x` counts as importing demewalk.worker.x."""
    tree = ast.parse(source, filename)
    top = {id(node) for node in tree.body}
    found: list[tuple[int, str, bool]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [f"{node.module}.{a.name}" if node.module == f"{TOP}.worker" else node.module for a in node.names]
        else:
            continue
        found += [(node.lineno, n, id(node) in top) for n in names if _package(n) == "worker"]
    return sorted(found)


def test_the_door_check_sees_imports_inside_functions_and_past_the_door() -> None:
    source = ("from demewalk.worker import simulate\nimport demewalk.worker.trial\n"
              "def f():\n    from demewalk.worker.render import Camera\nfrom demewalk.master import cli\n")
    assert worker_imports(source) == [(1, DOOR, True), (2, f"{TOP}.worker.trial", True),
                                      (4, f"{TOP}.worker.render", False)]


def test_master_imports_worker_only_through_the_door_at_the_top_of_its_files() -> None:
    modules = sorted((ROOT / "master").rglob("*.py"))
    found = [(str(path.relative_to(ROOT)), line, name, at_top) for path in modules
             for line, name, at_top in worker_imports(path.read_text(), str(path))]
    assert sum(name == DOOR for _, _, name, _ in found) >= 10  # the walk found the master's simulating commands
    bad = [f"{path}:{line} imports {name}" + ("" if at_top else " inside a block")
           for path, line, name, at_top in found
           if not at_top or (name != DOOR and (path, name) not in SIDE_IMPORTS)]
    assert not bad, "\n".join(bad)


def test_every_name_of_the_door_is_there() -> None:
    from demewalk.worker import simulate

    missing = [name for name in simulate.__all__ if not hasattr(simulate, name)]
    assert not missing and len(simulate.__all__) > 15, missing
    assert simulate.TrialRunner.__module__ == f"{TOP}.worker.trial"  # looked up in its own module, when asked


_LOADED = """
import sys
import demewalk.master.cli
heavy = ["pybullet", "demewalk.worker.trial", "demewalk.worker.world", "demewalk.worker.render"]
print(" ".join(m for m in heavy if m in sys.modules))
print("demewalk.worker.simulate" in sys.modules)
"""


def test_importing_the_command_line_loads_no_physics() -> None:
    res = subprocess.run([sys.executable, "-c", _LOADED], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    heavy, door = res.stdout.splitlines()
    assert (heavy, door) == ("", "True"), res.stdout  # the door is imported, nothing behind it


def test_the_check_sees_every_kind_of_import() -> None:
    source = (
        "import json\nimport demewalk.worker.trial\nfrom demewalk.master import cli\n"
        "def f():\n    from demewalk.worker.render import Camera\n"
        "if TYPE_CHECKING:\n    import demewalk.master.store as s\n"
        "from demewalk.common.config import RunConfig\nfrom masterful import x\nimport demewalk\n"
    )
    assert upward_imports(source) == [(2, "demewalk.worker.trial"), (3, "demewalk.master"),
                                      (5, "demewalk.worker.render"), (7, "demewalk.master.store")]


def test_nothing_in_common_imports_master_or_worker() -> None:
    modules = sorted((ROOT / "common").rglob("*.py"))
    assert len(modules) > 15  # the walk found the package
    bad = [f"{path.relative_to(ROOT)}:{line} imports {name}"
           for path in modules for line, name in upward_imports(path.read_text(), str(path))]
    assert not bad, "\n".join(bad)


# Imports each module of a package (argv[1]) first, with every other module of it forgotten: a
# circle (A imports B at module level, B imports A) fails for whichever of the two comes first.
_IMPORT_EACH_FIRST = """
import importlib, sys
failed = []
package = sys.argv[1]
for name in sys.argv[2:]:
    for loaded in [m for m in sys.modules if m == package or m.startswith(package + ".")]:
        del sys.modules[loaded]
    try:
        importlib.import_module(name)
    except ImportError as err:
        failed.append(f"{name}: {err}")
print("\\n".join(failed))
"""


def _common_modules() -> list[str]:
    names = []
    for path in sorted((ROOT / "common").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        names.append(".".join([TOP, *(parts[:-1] if parts[-1] == "__init__" else parts)]))
    return names


def test_every_module_of_common_can_be_imported_first() -> None:
    names = _common_modules()
    assert {f"{TOP}.common.{m}" for m in ("config", "deme_tests", "trajectories", "config.controller")} <= set(names)
    res = subprocess.run([sys.executable, "-c", _IMPORT_EACH_FIRST, f"{TOP}.common", *names], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "", res.stdout


def test_the_import_check_sees_a_circle(tmp_path: Path) -> None:
    # A positive control: two modules of a package that import each other at module level.
    pkg = tmp_path / "ground"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from ground.b import B\nA = 1\n")
    (pkg / "b.py").write_text("from ground.a import A\nB = 2\n")
    res = subprocess.run([sys.executable, "-c", _IMPORT_EACH_FIRST, "ground", "ground.a", "ground.b"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert sorted(line.split(":")[0] for line in res.stdout.splitlines()) == ["ground.a", "ground.b"], res.stdout

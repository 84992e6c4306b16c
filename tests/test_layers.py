"""The ground floor stays the ground floor: nothing in common/ imports master/ or worker/, and no
module of common/ needs another to be imported before it (no import circle inside common/).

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
        found += [(node.lineno, n) for n in names if n.split(".")[0] in UPPER]
    return sorted(found)


def test_the_check_sees_every_kind_of_import() -> None:
    source = (
        "import json\nimport worker.trial\nfrom master import cli\n"
        "def f():\n    from worker.render import Camera\n"
        "if TYPE_CHECKING:\n    import master.store as s\n"
        "from common.config import RunConfig\nfrom masterful import x\n"
    )
    assert upward_imports(source) == [(2, "worker.trial"), (3, "master"), (5, "worker.render"), (7, "master.store")]


def test_nothing_in_common_imports_master_or_worker() -> None:
    modules = sorted((ROOT / "common").rglob("*.py"))
    assert len(modules) > 15  # the walk found the package
    bad = [f"{path.relative_to(ROOT)}:{line} imports {name}"
           for path in modules for line, name in upward_imports(path.read_text(), str(path))]
    assert not bad, "\n".join(bad)


# Imports each module of common/ first, with every other module of common/ forgotten: a circle
# (A imports B at module level, B imports A) fails for whichever of the two comes first.
_IMPORT_EACH_FIRST = """
import importlib, sys
failed = []
for name in sys.argv[1:]:
    for loaded in [m for m in sys.modules if m == "common" or m.startswith("common.")]:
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
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def test_every_module_of_common_can_be_imported_first() -> None:
    names = _common_modules()
    assert {"common.config", "common.deme_tests", "common.trajectories", "common.config.controller"} <= set(names)
    res = subprocess.run([sys.executable, "-c", _IMPORT_EACH_FIRST, *names], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "", res.stdout


def test_the_import_check_sees_a_circle(tmp_path: Path) -> None:
    # A positive control: two modules of a package that import each other at module level.
    pkg = tmp_path / "common"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from common.b import B\nA = 1\n")
    (pkg / "b.py").write_text("from common.a import A\nB = 2\n")
    res = subprocess.run([sys.executable, "-c", _IMPORT_EACH_FIRST, "common.a", "common.b"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert sorted(line.split(":")[0] for line in res.stdout.splitlines()) == ["common.a", "common.b"], res.stdout

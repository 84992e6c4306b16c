"""The ground floor stays the ground floor: nothing in common/ imports master/ or worker/.

Every module of common/ is read as source (ast), so an import inside a function or under
TYPE_CHECKING counts as much as one at the top.
"""

from __future__ import annotations

import ast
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

"""The package as a user gets it: an sdist and a wheel built from the checkout's files, installed into a
fresh virtual environment outside the checkout, run from another folder, and giving the same run.

Also the layout's rules that make that work: every package folder is in the wheel, and no file
imports the bare folder names (common, master, worker, urdf), which in the checkout would import
as a second copy of every module beside demewalk.*.
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tomllib
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from tests.cluster_helpers import tables

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
#: The repository's package folders, installed as demewalk.<folder>.
BARE = tuple(SETUPTOOLS["package-dir"].values())
_BARE_RE = "|".join(BARE)
#: A one-generation run, small enough to take seconds.
RUN = ["--generations", "1", "--set", "evolution.max_alive=10", "--set", "evolution.deme_size=10",
       "--set", "trial.n_trials=1", "--set", "seed=4242", "--set", "evolution.genome_retention=all"]
#: The checkout's own `demewalk` command, as `python -m` runs it (the console script's module).
CHECKOUT_DEMEWALK = [sys.executable, "-m", PYPROJECT["project"]["scripts"]["demewalk"].partition(":")[0]]
_SKIP_DIRS = {".venv", ".git", "build", "dist", "__pycache__", ".pytest_cache", ".ruff_cache", ".hypothesis"}


def _files(*suffixes: str) -> list[Path]:
    """The checkout's files with these suffixes (or names), outside virtual environments and caches."""
    out = []
    for path in ROOT.rglob("*"):
        rel = path.relative_to(ROOT)
        if any(part in _SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts[:-1]):
            continue
        if path.is_file() and (path.suffix in suffixes or path.name in suffixes):
            out.append(path)
    return out


def _names_a_module(dotted: str) -> bool:
    """Whether 'folder.name...' names a module or package of the repository's package folders."""
    folder, _, rest = dotted.partition(".")
    name = re.match(r"\w+", rest)
    return name is not None and ((ROOT / folder / f"{name[0]}.py").is_file()
                                 or (ROOT / folder / name[0] / "__init__.py").is_file())


# -- the layout's rules (fast) ----------------------------------------------------------------------
def test_every_package_folder_is_in_the_wheel() -> None:
    found = set()
    for name, folder in SETUPTOOLS["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            found.add(".".join([name, *init.parent.relative_to(ROOT / folder).parts]))
    assert sorted(found) == sorted(SETUPTOOLS["packages"]), "pyproject.toml [tool.setuptools] packages"
    assert all(name.startswith("demewalk.") for name in SETUPTOOLS["package-dir"])


def _bare_uses(source: str, where: str) -> list[str]:
    """Where Python source names a bare package folder: an import, a module name in a string (an
    evaluator factory, a resource's package, a `-m` argument), or an import in a string of code."""
    bad = []
    for node in ast.walk(ast.parse(source, where)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            m = re.match(rf"({_BARE_RE})\.\w+", node.value)
            code = re.search(rf"\bfrom\s+({_BARE_RE})(\.\w+)*\s+import\b|(^|;)\s*import\s+({_BARE_RE})\b",
                             node.value, re.MULTILINE)
            if (m and _names_a_module(m[0])) or code:
                bad.append(f"{where}:{node.lineno}: the string {node.value[:60]!r}")
        bad += [f"{where}:{node.lineno}: import {n}" for n in names if n.split(".")[0] in BARE]
    return bad


def _bare_invocations(text: str, where: str) -> list[str]:
    """Where any text runs a bare package's module with `python -m`."""
    return [f"{where}:{i}: {line.strip()[:80]}" for i, line in enumerate(text.splitlines(), 1)
            if re.search(rf"-m\s+({_BARE_RE})\.\w", line)]


def test_nothing_imports_the_bare_package_names() -> None:
    """Imports, module names in strings and `-m` invocations in any text all name demewalk.*, and so
    does the console script."""
    bad = []
    for path in _files(".py"):
        bad += _bare_uses(path.read_text(), str(path.relative_to(ROOT)))
    for path in _files(".py", ".md", ".json5", ".yaml", ".sbatch", ".service", ".sh", "Dockerfile"):
        bad += _bare_invocations(path.read_text(), str(path.relative_to(ROOT)))
    assert not bad, "bare package names (write demewalk.<name>):\n" + "\n".join(bad)
    assert all(v.startswith("demewalk.") for v in PYPROJECT["project"]["scripts"].values())


def test_the_rule_sees_each_bare_use() -> None:
    # A positive control of the checks above. The bare names are spelled in two parts here, so that
    # neither the check nor the rewrite to demewalk.* (whose command is in the commit that made it)
    # sees them in this file.
    worker, common = "work" + "er", "comm" + "on"
    source = (f"from {common}.config import RunConfig\nimport {worker}.trial as t\nF = '{worker}.service:f'\n"
              f"C = 'import sys; from {worker}.trial import TrialRunner'\n")
    assert sorted(b.split(": ", 1)[1] for b in _bare_uses(source, "x.py")) == sorted([
        f"import {common}.config", f"import {worker}.trial", f"the string '{worker}.service:f'",
        f"the string 'import sys; from {worker}.trial import TrialRunner'"])
    assert _bare_uses(source.replace(common, "demewalk." + common).replace(f"{worker}.", f"demewalk.{worker}."),
                      "x.py") == []
    assert len(_bare_invocations(f"    python -m {worker}.service --connect x\n", "README.md")) == 1
    assert not _names_a_module("master.log")


# -- built, installed, run -------------------------------------------------------------------------
def _env() -> dict[str, str]:
    """The environment for the installed commands: nothing that points back into the checkout."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}


def _ok(cmd: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{' '.join(cmd)} -> {res.returncode}\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}"
    return res


def _one_line(res: subprocess.CompletedProcess[str], *fragments: str) -> None:
    """The bad-input contract: exit 2, one line on stderr holding every fragment, no traceback."""
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and "Traceback" not in res.stderr, (res.returncode, res.stderr)
    assert lines[0].startswith("demewalk") and all(f in lines[0] for f in fragments), lines[0]


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bin/ of a fresh virtual environment holding the wheel built from the checkout's files."""
    tmp = tmp_path_factory.mktemp("wheel")
    # Build from a copy of what git tracks, so that the package cannot lean on untracked files.
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    src = tmp / "src"
    for rel in filter(None, listed.decode().split("\0")):
        if (ROOT / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, src / rel)
    dist = tmp / "dist"
    _ok([sys.executable, "-m", "build", "--outdir", str(dist), str(src)], tmp)
    (sdist,), (wheel,) = sorted(dist.glob("*.tar.gz")), sorted(dist.glob("*.whl"))

    with zipfile.ZipFile(wheel) as zf:
        tops = {n.split("/")[0] for n in zf.namelist()}
        assert tops == {"demewalk", f"demewalk-{PYPROJECT['project']['version']}.dist-info"}, tops
        for rel in ("urdf/dexter.urdf", "urdf/dexter.urdf.sha256", "common/data/balancer.json",
                    "common/data/balancer.meta.json", "common/data/walker.json", "master/dashboard/static/index.html"):
            assert zf.read(f"demewalk/{rel}") == (ROOT / rel).read_bytes(), rel
    with tarfile.open(sdist) as tf:
        assert any(n.endswith("/urdf/dexter.urdf") for n in tf.getnames())

    # A fresh environment without pip of its own (ensurepip costs seconds and the package needs no
    # pip): the checkout's pip installs into it.
    venv = tmp / "venv"
    _ok([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp)
    # The checkout's versions of every dependency, so that the two runs compare like with like.
    freeze = _ok([sys.executable, "-m", "pip", "freeze", "--exclude", "demewalk"], tmp).stdout
    constraints = tmp / "constraints.txt"
    constraints.write_text("".join(ln + "\n" for ln in freeze.splitlines() if " @ " not in ln and "==" in ln))
    _ok([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--quiet", "-c",
         str(constraints), str(wheel)], tmp)
    return venv / "bin"


def test_the_installed_wheel_runs_the_same_run_as_the_checkout(installed: Path, tmp_path: Path) -> None:
    demewalk = str(installed / "demewalk")
    with ThreadPoolExecutor(max_workers=3) as pool:
        # One generation in this process from the installed package (its first run: numba compiles
        # its kernels, the longest step) and the same run from the checkout, side by side; the
        # quick checks of the installed commands beside them.
        wheel = pool.submit(_ok, [demewalk, "run", "--single-process", "--db", "wheel.db", *RUN], tmp_path)
        checkout = pool.submit(_ok, [*CHECKOUT_DEMEWALK, "run", "--single-process", "--db", "checkout.db", *RUN],
                               tmp_path)
        where = pool.submit(_ok, [str(installed / "python"), "-c", "from demewalk.common.resources import ROBOT_FILE; "
                                  "import demewalk.worker.service as s; print(ROBOT_FILE); print(s.__file__)"],
                            tmp_path)
        config = pool.submit(_ok, [demewalk, "config"], tmp_path)
        checkout_config = pool.submit(_ok, [*CHECKOUT_DEMEWALK, "config"], tmp_path)
        worker_help = pool.submit(_ok, [demewalk, "worker", "--help"], tmp_path)
        paths = where.result().stdout.split()
        assert all(Path(p).is_relative_to(installed.parent) for p in paths), f"not the installed package: {paths}"
        assert config.result().stdout == checkout_config.result().stdout
        assert "usage: demewalk worker" in worker_help.result().stdout
        wheel.result()
        checkout.result()
    # The same generation with local worker processes (`python -m` and spawned children of the
    # installed package), once the first run has compiled the kernels they load.
    _ok([demewalk, "run", "--processes", "2", "--db", "workers.db", *RUN], tmp_path)
    reference = tables(tmp_path / "checkout.db")
    assert len(reference["evaluations"]) == 10
    assert tables(tmp_path / "wheel.db") == reference
    assert tables(tmp_path / "workers.db") == reference


def _run_all(demewalk: str, commands: list[list[str]], cwd: Path) -> list[subprocess.CompletedProcess[str]]:
    """The installed command with each argv, two at a time."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(lambda argv: subprocess.run([demewalk, *argv], cwd=cwd, env=_env(), capture_output=True,
                                                         text=True, timeout=120), commands))


def test_a_missing_or_altered_installed_robot_is_one_line(installed: Path, tmp_path: Path) -> None:
    demewalk = str(installed / "demewalk")
    robot = Path(_ok([str(installed / "python"), "-c", "from demewalk.common.resources import ROBOT_FILE; "
                      "print(ROBOT_FILE)"], tmp_path).stdout.strip())
    original = robot.read_bytes()
    commands = [["config"], ["evaluate", "--genome", "zero", "--deme", "0"],
                ["run", "--single-process", "--db", "new.db", *RUN], ["worker", "--connect", "tcp/127.0.0.1:9"]]
    try:
        robot.unlink()
        for res in _run_all(demewalk, commands, tmp_path):
            _one_line(res, str(robot), "does not exist")
        robot.write_bytes(original.replace(b'value="21.0000"', b'value="22.0000"'))
        for res in _run_all(demewalk, commands, tmp_path):
            _one_line(res, str(robot), "not the one this config was made with")
    finally:
        robot.write_bytes(original)
    assert not (tmp_path / "new.db").exists()
    _ok([demewalk, "config"], tmp_path)

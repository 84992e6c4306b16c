"""deploy/kubernetes/demewalk.yaml against the API schemas of several Kubernetes versions, strictly
(an unknown field fails), with the kubernetes-validate package; no cluster is needed."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from deploy.checks.support import ROOT, log, sh

MANIFESTS = ROOT / "deploy" / "kubernetes" / "demewalk.yaml"
#: Three current minor versions (the package ships the schemas of each).
VERSIONS = ("1.35.0", "1.36.0", "1.37.0")


def _validate(path: Path, version: str) -> tuple[int, str]:
    exe = Path(sys.executable).with_name("kubernetes-validate")
    if not exe.is_file() and shutil.which("kubernetes-validate") is None:
        pytest.fail("kubernetes-validate is not installed (pip install kubernetes-validate)")
    cmd = str(exe) if exe.is_file() else "kubernetes-validate"
    out = sh([cmd, "--strict", "-k", version, str(path)], check=False, timeout=120)
    return out.returncode, out.stdout + out.stderr


@pytest.mark.parametrize("version", VERSIONS)
def test_manifests_pass_the_schemas(version: str) -> None:
    code, text = _validate(MANIFESTS, version)
    assert code == 0, text
    assert text.count("passed for resource") == 5, text
    log(f"kubernetes: demewalk.yaml passes kubernetes-validate --strict for {version}")


def test_the_validation_catches_a_wrong_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(MANIFESTS.read_text().replace("containerPort: 7447", "containerPort: zenoh-port"))
    code, text = _validate(bad, VERSIONS[-1])
    assert code != 0, text

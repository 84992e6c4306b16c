import hashlib
from pathlib import Path
from xml.etree import ElementTree

import pytest

from demewalk.common.resources import ROBOT_FILE, ROBOT_SHA256_FILE
from demewalk.common.robot import JOINTS, LINKS, TORSO_LINK
from demewalk.urdf import make_dexter

URDF_DIR = Path(__file__).resolve().parents[1] / "urdf"


def _generator():
    return make_dexter


def test_committed_urdf_is_what_the_generator_writes():
    assert (URDF_DIR / "dexter.urdf").read_text() == _generator().urdf_text()


def test_the_shipped_robot_and_its_digest_are_what_the_generator_writes():
    """The files the package ships (found as every reader finds them) are those make_dexter.py writes."""
    text = make_dexter.urdf_text()
    assert ROBOT_FILE.read_bytes() == text.encode()
    assert ROBOT_FILE.samefile(make_dexter.OUT) and ROBOT_SHA256_FILE.samefile(make_dexter.OUT_SHA256)
    assert ROBOT_SHA256_FILE.read_text() == make_dexter.sha256_text(text)
    assert ROBOT_SHA256_FILE.read_text().split()[0] == hashlib.sha256(ROBOT_FILE.read_bytes()).hexdigest()


def test_mass_height_and_names():
    gen = _generator()
    root = ElementTree.parse(URDF_DIR / "dexter.urdf").getroot()
    masses = [float(link.find("inertial/mass").get("value")) for link in root.findall("link")]
    assert sum(masses) == pytest.approx(45.0, abs=0.5)
    assert 1.3 < gen.standing_height_m() < 1.6
    assert [j.get("name") for j in root.findall("joint")] == list(JOINTS)
    assert [link.get("name") for link in root.findall("link")] == [TORSO_LINK, *LINKS]


def test_inertias_are_those_of_the_shapes():
    gen = _generator()
    box = gen.Body("box", (0.2, 0.3, 0.4), 12.0)
    ixx, _iyy, izz = box.inertia()
    assert ixx == pytest.approx(12.0 * (0.09 + 0.16) / 12)
    assert izz == pytest.approx(12.0 * (0.04 + 0.09) / 12)
    cyl = gen.Body("cylinder", (0.05, 0.4), 5.0)
    assert cyl.inertia()[2] == pytest.approx(0.5 * 5.0 * 0.05**2)
    # Every link's principal moments satisfy the triangle inequality (physically realisable).
    root = ElementTree.parse(URDF_DIR / "dexter.urdf").getroot()
    for link in root.findall("link"):
        i = link.find("inertial/inertia")
        a, b, c = (float(i.get(k)) for k in ("ixx", "iyy", "izz"))
        assert a + b >= c and b + c >= a and a + c >= b, link.get("name")

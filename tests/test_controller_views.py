"""Watching an exported controller with no database: animate, filmstrip and replay take --controller."""

from __future__ import annotations

import json
from pathlib import Path

from PIL import Image

from tests.viz_fixtures import run_cli, tiny_db  # noqa: F401  (fixture)

SMALL = ["--width", "64", "--height", "48"]


def _export(tiny_db: Path, tmp_path: Path) -> Path:  # noqa: F811
    out = tmp_path / "ctrl.json"
    assert run_cli("export", str(tiny_db), "--deme", "0", "--out", str(out)).code == 0
    return out


def test_animate_and_filmstrip_show_a_controller_file_on_any_deme(tiny_db: Path, tmp_path: Path) -> None:  # noqa: F811
    ctrl = _export(tiny_db, tmp_path)
    gif = tmp_path / "walk.gif"
    res = run_cli("animate", "--controller", str(ctrl), "--deme", "2", "--frame-ms", "200", *SMALL, "--out", str(gif))
    assert res.code == 0, res.err
    with Image.open(gif) as im:
        assert im.n_frames >= 2 and im.size == (64, 48)
    strip = tmp_path / "strip.png"
    res = run_cli("filmstrip", "--controller", str(ctrl), "--deme", "0", "--deme", "1", "--frames", "3", *SMALL,
                  "--out", str(strip))
    assert res.code == 0, res.err
    with Image.open(strip) as im:
        assert im.size[0] >= 3 * 64 and im.size[1] >= 2 * 48  # two rows of three frames
    # Its own deme and first trial seed replay the trial it was scored on.
    doc = json.loads(ctrl.read_text())
    same = run_cli("animate", "--controller", str(ctrl), "--deme", str(doc["provenance"]["deme"]), "--frame-ms",
                   "400", *SMALL, "--out", str(tmp_path / "own.gif"))
    assert same.code == 0, same.err


def test_bad_controller_requests_get_one_clear_line(tiny_db: Path, tmp_path: Path) -> None:  # noqa: F811
    ctrl = _export(tiny_db, tmp_path)
    broken = tmp_path / "broken.json"
    broken.write_text(ctrl.read_text().replace('"weights": [', '"weights": [1e40, ', 1))
    gif = str(tmp_path / "x.gif")
    cases = {
        ("animate", "--controller", str(tmp_path / "missing.json"), "--out", gif): "does not exist",
        ("animate", "--controller", str(broken), "--out", gif): str(broken),
        ("animate", "--controller", str(ctrl), "--controller", str(ctrl), "--out", gif): "one controller",
        ("animate", str(tiny_db), "--controller", str(ctrl), "--out", gif): "not both",
        ("animate", "--controller", str(ctrl), "--deme", "99", "--out", gif): "outside the ladder",
        ("animate", str(ctrl), "--deme", "0", "--out", gif): "looks like a controller file",
        ("animate", "--out", gif): "--controller FILE",
        ("animate", str(tiny_db), "--out", gif): "--deme K is required",
    }
    for argv, words in cases.items():
        res = run_cli(*argv)
        assert res.code == 2, (argv, res.err)
        assert words in res.err and len(res.err.strip().splitlines()) == 1, (argv, res.err)
    assert not Path(gif).exists()


def test_walker_names_the_shipped_walker_wherever_a_controller_file_is_asked_for(tmp_path: Path) -> None:
    from demewalk.common.resources import WALKER_FILE
    from demewalk.master.export import controller_path

    assert controller_path("walker") == WALKER_FILE and controller_path("walker.json") == Path("walker.json")
    strips = []
    for name in ("walker", str(WALKER_FILE)):
        out = tmp_path / f"{len(strips)}.png"
        res = run_cli("filmstrip", "--controller", name, "--deme", "0", "--frames", "2", *SMALL, "--out", str(out))
        assert res.code == 0, res.err
        strips.append(out.read_bytes())
    assert strips[0] == strips[1]

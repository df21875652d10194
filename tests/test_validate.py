"""``basecal validate``: every check of ``run`` without estimating; a table of problems, exit 1 on any."""

from __future__ import annotations

import json
import shutil
import struct
import zlib
from pathlib import Path

import pytest

from cli_helpers import DEMO, assert_ok, basecal, tree_hash
from synth.app.validate_cmd import EXIT_PROBLEMS, validate_dataset

#: Frames of the trimmed copies (3 points x 2 sessions).
KEEP_POINTS = (0, 4, 8)


@pytest.fixture
def ds(tmp_path) -> Path:
    d = Path(shutil.copytree(DEMO, tmp_path / "ds", ignore=shutil.ignore_patterns("truth.json")))
    m = json.loads((d / "dataset.json").read_text())
    m["frames"] = [f for f in m["frames"] if f["point"] in KEEP_POINTS]
    (d / "dataset.json").write_text(json.dumps(m))
    return d


def _manifest(d):
    return json.loads((d / "dataset.json").read_text())


def _save(d, m):
    (d / "dataset.json").write_text(json.dumps(m))


def png_header_only(width: int, height: int) -> bytes:
    """A small PNG file whose header declares ``width x height`` (a decompression bomb's header)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + chunk(b"IEND", b"")


def test_demo_is_valid_with_a_one_line_summary():
    rc, out, err = basecal("validate", DEMO)
    assert rc == 0 and err == ""
    assert out.strip().splitlines() == [f"{DEMO}: valid: 36 frames (36 images, 36 joint readings), pairs: camera 18, encoders 18"]
    doc = json.loads(assert_ok(basecal("validate", DEMO, "--json")))
    assert doc["ok"] and doc["problems"] == [] and doc["pairs"] == {"camera": 18, "encoders": 18}


def test_problems_table_names_file_frame_and_field(ds):
    (ds / "planned/004.png").write_bytes(b"not an image")
    (ds / "actual/008.png").unlink()
    (ds / "actual/000.png").write_bytes(png_header_only(30000, 30000))
    before = tree_hash(ds)
    rc, out, err = basecal("validate", ds)
    assert rc == EXIT_PROBLEMS and "Traceback" not in err
    lines = out.strip().splitlines()
    assert lines[0].split() == ["file", "frame", "field", "problem"]
    body = "\n".join(lines)
    assert "planned/004.png" in body and "not a PNG, TIFF or JPEG file" in body
    assert "actual/008.png" in body and "no such file" in body
    assert "actual/000.png" in body and "image is 30000x30000, expected 640x480" in body
    assert lines[-1] == f"{ds}: 3 problem(s)"  # the joints of those frames still give 3 encoder pairs
    doc = json.loads(basecal("validate", ds, "--json")[1])
    assert not doc["ok"]
    probs = {p["file"]: p for p in doc["problems"]}
    assert probs["planned/004.png"]["field"] == "image" and probs["planned/004.png"]["frame"] == 1
    assert tree_hash(ds) == before


def test_structural_problem_and_unknown_key(ds):
    m = _manifest(ds)
    m["frames"][2]["joint"] = m["frames"][2].pop("joints")
    _save(ds, m)
    rep = validate_dataset(ds)
    assert not rep.ok and len(rep.problems) == 1
    p = rep.problems[0]
    assert (p.file, p.frame, p.field) == ("dataset.json", 2, "joint") and "did you mean 'joints'" in p.reason


def test_every_independent_manifest_problem_listed_not_only_the_first(ds):
    """Manifest problems in separate parts (top-level keys, camera, robot, noise, three frames) are all listed,
    in manifest order; a NaN found by the whole-manifest scan is not listed again by its part; the summary says
    what is checked once the manifest is valid. ``basecal run`` still stops at the first."""
    m = _manifest(ds)
    m["comment"] = "x"
    m["camera"]["K"][0][0] = -5.0
    m["robot"]["dh"][2]["theta"] = 0.0
    m["noise"]["pixel_std"] = 1e6
    m["frames"][1]["joints"] = [0.0] * 5
    m["frames"][3]["session"] = "Planned"
    m["frames"][4]["point"] = -1
    _save(ds, m)
    rep = validate_dataset(ds)
    assert [(p.frame, p.field) for p in rep.problems] == [
        (None, "comment"), (None, "camera.K"), (None, "robot.dh[2].theta"), (None, "noise.pixel_std"),
        (1, "joints"), (3, "session"), (4, "point")], rep.problems
    assert not rep.manifest_ok and "7 problem(s) in the manifest" in rep.summary()
    assert "checked once it is valid" in rep.summary()
    rc, out, _ = basecal("validate", ds, "--json")
    doc = json.loads(out)
    assert rc == EXIT_PROBLEMS and len(doc["problems"]) == 7 and doc["manifest_ok"] is False
    rc, _, err = basecal("run", ds, "--out", ds.parent / "out")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "comment" in err  # run: the first problem only

    m = _manifest(ds)
    m.pop("comment")
    m["camera"]["K"][0][0] = float("nan")  # found by the scan of the whole manifest, and by the camera's check
    (ds / "dataset.json").write_text(json.dumps(m))
    assert [p.field for p in validate_dataset(ds).problems].count("camera.K") == 1


def test_implausible_numbers_refused_with_the_field(ds):
    cases = [("camera", "T_base_camera", lambda c: c["T_base_camera"][2].__setitem__(3, 1e308), "camera.T_base_camera"),
             ("camera", "K", lambda c: c["K"][0].__setitem__(0, 1e-6), "camera.K"),
             ("camera", "dist", lambda c: c.__setitem__("dist", [1e6, 0, 0, 0, 0]), "camera.dist")]
    original = _manifest(ds)
    for _, _, change, field in cases:
        m = json.loads(json.dumps(original))
        change(m["camera"])
        _save(ds, m)
        rep = validate_dataset(ds)
        assert [p.field for p in rep.problems] == [field], rep.problems


def test_too_few_pairs_and_robot_problems(ds):
    m = _manifest(ds)
    m["frames"] = [f for f in m["frames"] if f["point"] != 8]
    _save(ds, m)
    rep = validate_dataset(ds)
    assert [p.field for p in rep.problems] == ["frames"] and "at least 3" in rep.problems[0].reason


def test_joints_that_put_the_target_behind_the_camera_warn(ds):
    m = _manifest(ds)
    m["camera"]["T_base_camera"][2][3] = -900.0  # camera 900 mm below the base, looking down
    _save(ds, m)
    rep = validate_dataset(ds)
    assert rep.ok and any("behind the camera" in w for w in rep.warnings)


class _TTY:
    """A stderr that says it is a terminal (tqdm then draws)."""

    def __init__(self):
        import io

        self.buf = io.StringIO()

    def isatty(self):
        return True

    def write(self, s):
        return self.buf.write(s)

    def flush(self):
        pass


@pytest.mark.parametrize("quiet", [False, True])
def test_progress_bar_on_a_terminal_only_and_not_under_quiet(ds, monkeypatch, capsys, quiet):
    import sys

    from synth.app.cli import main

    tty = _TTY()
    monkeypatch.setattr(sys, "stderr", tty)
    rc = main(["validate", str(ds)] + (["--quiet"] if quiet else []))
    assert rc == 0
    drew = "checking images" in tty.buf.getvalue()
    assert drew is (not quiet)
    monkeypatch.undo()
    rc, out, err = basecal("validate", ds)  # not a terminal: no bar
    assert rc == 0 and err == ""

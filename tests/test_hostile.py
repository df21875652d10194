"""Hostile input, class by class (issue 12), and a catalogue of bad inputs to every command.

Every case runs ``basecal`` on a fresh copy of a small slice of ``datasets/demo``
(6 grid points, 12 frames) broken in one way, and checks its outcome:

* ``refused``: exit status 2, exactly one line on stderr naming the file and
  the field (or the flag) and what would be accepted, nothing written, the
  input unchanged (``validate`` reports problems with exit status 1 and its
  table instead);
* ``dropped``: exit status 0 (or 3: result written, sensors disagree), the bad
  frame left out and listed with its reason;
* ``accepted``: exit status 0 or 3 (with the warning the needles name, e.g.
  the camera/encoder disagreement of a radius typed 10x too large).

Always: no traceback, the input folder's hash unchanged, under
``CASE_TIME_LIMIT_S``. ``test_catalogue_counts`` prints the tally.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from cli_helpers import DEMO, REPO, assert_refused, basecal, tree_hash

#: Seconds a catalogue case may take (a hang is a failure).
CASE_TIME_LIMIT_S = 20.0
#: Grid points of the small slice of the demo the cases break.
POINTS = (0, 4, 8, 10, 13, 17)


# --------------------------------------------------------------------------- the small dataset


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("base") / "ds"
    shutil.copytree(DEMO, d, ignore=shutil.ignore_patterns("truth.json"))
    m = json.loads((d / "dataset.json").read_text())
    m["frames"] = [f for f in m["frames"] if f["point"] in POINTS]
    (d / "dataset.json").write_text(json.dumps(m, indent=1))
    for sub in ("planned", "actual"):
        for q in (d / sub).iterdir():
            if int(q.stem) not in POINTS:
                q.unlink()
    return d


@pytest.fixture(scope="module")
def result(base, tmp_path_factory) -> Path:
    """``result.json`` of a run on the small dataset."""
    out = tmp_path_factory.mktemp("res")
    rc, _, err = basecal("run", base, "--out", out, "--quiet")
    assert rc in (0, 3), err
    return out / "result.json"


def _m(d: Path) -> dict:
    return json.loads((d / "dataset.json").read_text())


def _edit(fn):
    """A case's breakage: ``fn(manifest)`` edits the manifest in place."""
    def apply(d: Path):
        m = _m(d)
        fn(m)
        (d / "dataset.json").write_text(json.dumps(m, indent=1))
    return apply


def _set(path: str, value):
    """Set ``manifest[path]`` (dotted keys, [i] indices)."""
    keys = [int(k) if k.isdigit() else k for k in path.replace("[", ".").replace("]", "").split(".")]

    def fn(m):
        x = m
        for k in keys[:-1]:
            x = x[k]
        x[keys[-1]] = value(x[keys[-1]]) if callable(value) else value
    return _edit(fn)


def _rename(path: str, new: str):
    keys = path.split(".")

    def fn(m):
        x = m
        for k in keys[:-1]:
            x = x[int(k)] if k.isdigit() else x[k]
        x[new] = x.pop(keys[-1])
    return _edit(fn)


def _write(rel: str, data: bytes):
    def apply(d: Path):
        (d / rel).write_bytes(data)
    return apply


def _text(content: str):
    return _write("dataset.json", content.encode())


def png_bomb(width: int, height: int) -> bytes:
    """A tiny PNG whose header declares ``width x height``."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 4096)) + chunk(b"IEND", b""))


def _damage(rel: str, how: str):
    def apply(d: Path):
        p = d / rel
        data = p.read_bytes()
        if how == "truncate":
            p.write_bytes(data[: len(data) // 2])
        elif how == "flip":
            b = bytearray(data)
            b[len(b) // 2] ^= 0xFF
            p.write_bytes(bytes(b))
        elif how == "empty":
            p.write_bytes(b"")
        elif how == "text":
            p.write_text("this is not an image\n")
        elif how == "bomb":
            p.write_bytes(png_bomb(30000, 30000))
        elif how == "float-tiff":
            p.unlink()
            cv2.imwrite(str(p.with_suffix(".tif")), np.zeros((480, 640), np.float32))
            _set("frames[1].image", "planned/004.tif")(d)
        elif how == "huge":
            with open(p, "wb") as fh:
                fh.truncate(3 * 2**30)  # sparse: 3 GiB claimed, nothing on disk
        elif how == "jpeg-corrupt":
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            ok, buf = cv2.imencode(".jpg", img)
            b = bytearray(buf.tobytes())
            b[len(b) // 2: len(b) // 2 + 16] = b"\xff" * 16
            p.unlink()
            p.with_suffix(".jpg").write_bytes(bytes(b))
            _set("frames[1].image", "planned/004.jpg")(d)
        elif how == "missing":
            p.unlink()
        elif how == "wrong-size":
            cv2.imwrite(str(p), np.zeros((240, 320), np.uint8))
        elif how == "dir":
            p.unlink()
            p.mkdir()
        elif how == "symlink-out":
            p.unlink()
            os.symlink("/etc/hostname", p)
    return apply


def _many_frames(n: int):
    def fn(m):
        m["frames"] = [{"session": "planned", "point": i, "joints": [0.0] * 6} for i in range(n)]
        del m["grid"]
    return _edit(fn)


def _chain(*fns):
    def apply(d):
        for f in fns:
            f(d)
    return apply


def _nan_joints(d: Path):
    m = _m(d)
    m["frames"][3]["joints"][2] = float("nan")
    (d / "dataset.json").write_text(json.dumps(m))  # json writes NaN


def _nan_in_K(d: Path):
    m = _m(d)
    m["camera"]["K"][0][0] = float("nan")
    (d / "dataset.json").write_text(json.dumps(m))


# --------------------------------------------------------------------------- the catalogue
# (id, breakage, argv with {ds} {out} {res}, expected outcome, needles in the one line / the listing)

R = ["run", "{ds}", "--out", "{out}"]


def _report(*flags):
    """``basecal report`` with these flags, writing into the case's output folder."""
    return ["report", *flags, "--out", "{out}"]


MANIFEST = [
    ("unknown top-level key", _set("comment", "hi"), R, "refused", ["dataset.json", "field 'comment'", "unknown key"]),
    ("misspelt joints key", _rename("frames.2.joints", "joint"), R, "refused", ["frames[2]", "did you mean 'joints'"]),
    ("misspelt noise key", _rename("noise.pixel_std", "pixel_sd"), R, "refused", ["noise.pixel_sd", "pixel_std"]),
    ("camera k for K", _rename("camera.K", "k"), R, "refused", ["camera.k", "did you mean 'K'"]),
    ("extra key in a DH row", _set("robot.dh[2].theta", 0.0), R, "refused", ["robot.dh[2].theta", "unknown key"]),
    ("fused sensors key in a manifest", _set("sensors", {"fused": "yes"}), R, "refused", ["field 'sensors'"]),
    ("wrong format", _set("format", "basecal"), R, "refused", ["field 'format'", "expected 'basecal-dataset'"]),
    ("version 2", _set("version", 2), R, "refused", ["field 'version'", "reads version 1"]),
    ("truncated JSON", _text('{"format": "basecal-dataset", "version": 1, "camera": {'), R, "refused",
     ["dataset.json", "line 1", "invalid JSON"]),
    ("manifest is a list", _text("[1, 2, 3]"), R, "refused", ["dataset.json", "must be a JSON object"]),
    ("duplicate key", _text('{"format": "basecal-dataset", "format": "x"}'), R, "refused", ["duplicate key 'format'"]),
    ("not UTF-8", _write("dataset.json", b"\xff\xfe{}"), R, "refused", ["dataset.json", "not UTF-8"]),
    ("frames not a list", _set("frames", {"a": 1}), R, "refused", ["field 'frames'", "expected a list"]),
    ("no frames", _set("frames", []), R, "refused", ["usable pair"]),
    ("session Planned", _set("frames[0].session", "Planned"), R, "refused", ["frames[0]", "unknown session 'Planned'"]),
    ("negative point", _set("frames[0].point", -1), R, "refused", ["field 'point'", "must be >= 0"]),
    ("fractional point", _set("frames[0].point", 1.5), R, "refused", ["field 'point'", "expected an integer"]),
    ("astronomical point", _set("frames[0].point", 10**30), R, "refused", ["field 'point'", "beyond"]),
    ("duplicate session and point", _set("frames[1].point", 0), R, "refused", ["duplicate (session, point)"]),
    ("absolute image path", _set("frames[0].image", "/etc/passwd"), R, "refused", ["frames[0]", "is absolute"]),
    ("image path leaves the folder", _set("frames[0].image", "../../x.png"), R, "refused", ["leaves the dataset folder"]),
    ("empty image path", _set("frames[0].image", ""), R, "refused", ["field 'image'", "empty path"]),
    ("backslash image path", _set("frames[0].image", "planned\\000.png"), R, "refused", ["use '/'"]),
    ("NUL in image path", _set("frames[0].image", "planned/0\u0000.png"), R, "refused", ["NUL"]),
    ("joints as a string", _set("frames[0].joints", "0,0,0,0,0,0"), R, "refused", ["field 'joints'", "list of numbers"]),
    ("five joints", _set("frames[0].joints", [0.0] * 5), R, "refused", ["expected 6 numbers", "got 5"]),
    ("joints with a string", _set("frames[0].joints", [0, 0, "x", 0, 0, 0]), R, "refused", ["field 'joints'"]),
    ("frame with neither image nor joints", _edit(lambda m: m["frames"][0].pop("joints") and m["frames"][0].pop("image")),
     R, "refused", ["neither an image nor joints"]),
    ("robot without dh or urdf", _edit(lambda m: m["robot"].pop("dh")), R, "refused", ["robot.dh", "'dh' rows or a 'urdf'"]),
    ("urdf file missing", _edit(lambda m: (m["robot"].pop("dh"), m["robot"].update(urdf="robot.urdf", tip="flange"))),
     R, "refused", ["robot.urdf", "no such file"]),
    ("target shape cube", _set("target.shape", "cube"), R, "refused", ["target.shape", "'sphere' or 'disc'"]),
    ("50,001 frames", _many_frames(50_001), R, "refused", ["50001 frames exceed the cap of 50000", "--max-frames"]),
]

NUMBERS = [
    ("camera 1e308 mm away", _set("camera.T_base_camera[2][3]", 1e308), R, "refused",
     ["camera.T_base_camera", "workspace bound"]),
    ("camera pose in metres", _edit(lambda m: [r.__setitem__(3, r[3] / 1000) for r in m["camera"]["T_base_camera"][:3]]),
     R, "accepted", ["camera and encoders disagree"]),
    ("radius 120 for a 12 mm sphere, no area law", _edit(lambda m: (m["target"].pop("area_law"), m["target"].update(radius=120.0))),
     R, "accepted", ["camera and encoders disagree"]),
    ("fx 1e-6", _set("camera.K[0][0]", 1e-6), R, "refused", ["camera.K", "fx = 1e-06 px is implausible"]),
    ("cx -1e6", _set("camera.K[0][2]", -1e6), R, "refused", ["camera.K", "cx = -1e+06 px"]),
    ("skew 1e5", _set("camera.K[0][1]", 1e5), R, "refused", ["camera.K", "skew"]),
    ("k1 1e6", _set("camera.dist", [1e6, 0, 0, 0, 0]), R, "refused", ["camera.dist", "cannot invert"]),
    ("k1 -5 folds the image", _set("camera.dist", [-5.0, 0, 0, 0, 0]), R, "refused", ["camera.dist"]),
    ("three distortion coefficients", _set("camera.dist", [0, 0, 0]), R, "refused", ["camera.dist", "got a list of 3"]),
    ("NaN in K", _nan_in_K, R, "refused", ["camera.K", "NaN or infinity"]),
    ("scaled rotation", _edit(lambda m: [r.__setitem__(k, 2 * r[k]) for r in m["camera"]["T_base_camera"][:3] for k in range(3)]),
     R, "refused", ["camera.T_base_camera"]),
    ("joints in degrees", _edit(lambda m: [f.__setitem__("joints", [math.degrees(q) for q in f["joints"]]) for f in m["frames"]]),
     R, "refused", ["field 'joints'", "degrees?"]),
    ("joints 1e308", _set("frames[3].joints[1]", 1e308), R, "refused", ["frames[3]", "outside its accepted range"]),
    ("NaN joints", _nan_joints, R, "dropped", ["encoders", "NaN or infinity"]),
    ("joints beyond robot.joint_limits", _set("robot.joint_limits", [[-1.0, 1.0]] * 6), R, "refused",
     ["field 'joints'", "robot.joint_limits"]),
    ("radius 120 for a 12 mm sphere", _set("target.radius", 120.0), R, "refused", ["target.area_law.A0", "disagrees"]),
    ("radius 0", _set("target.radius", 0), R, "refused", ["target.radius", "must be > 0"]),
    ("radius 1e9", _set("target.radius", 1e9), R, "refused", ["target.radius", "beyond the bound"]),
    ("negative A0", _set("target.area_law.A0", -5.0), R, "refused", ["target.area_law.A0", "must be > 0"]),
    ("image size 30000 x 30000", _set("camera.image_size", [30000, 30000]), R, "refused",
     ["camera.image_size", "beyond the largest accepted image"]),
    ("image size zero", _set("camera.image_size", [0, 480]), R, "refused", ["camera.image_size", "must be >= 1"]),
    ("image size float", _set("camera.image_size", [640.5, 480]), R, "refused", ["camera.image_size", "integer"]),
    ("pixel_std 1e6", _set("noise.pixel_std", 1e6), R, "refused", ["noise.pixel_std", "beyond 50 px"]),
    ("joint_std negative", _set("noise.joint_std", -1.0), R, "refused", ["noise.joint_std", "must be >= 0"]),
    ("joint_std a string", _set("noise.joint_std", "small"), R, "refused", ["noise.joint_std", "expected a number"]),
    ("grid point 1e308", _set("grid[2][0]", 1e308), R, "refused", ["field 'grid'", "point 2"]),
    ("DH length 1e9", _set("robot.dh[1].a", 1e9), R, "refused", ["robot.dh[1].a", "beyond the bound"]),
    ("DH alpha in degrees", _set("robot.dh[0].alpha", 90.0), R, "refused", ["robot.dh[0].alpha", "degrees?"]),
    ("huge integer", _text('{"format": "basecal-dataset", "version": 1, "camera": {"image_size": [1' + "0" * 400 + ', 1]}}'),
     R, "refused", ["camera.image_size"]),
]

IMAGES = [
    ("corrupt PNG (a flipped byte)", _damage("planned/004.png", "flip"), R, "dropped", ["planned/004.png", "corrupt"]),
    ("truncated PNG", _damage("planned/004.png", "truncate"), R, "dropped", ["planned/004.png"]),
    ("empty image file", _damage("planned/004.png", "empty"), R, "dropped", ["planned/004.png", "empty file"]),
    ("text named .png", _damage("planned/004.png", "text"), R, "dropped", ["not a PNG, TIFF or JPEG"]),
    ("PNG header 30000 x 30000", _damage("planned/004.png", "bomb"), R, "dropped", ["30000x30000", "not decoded"]),
    ("32-bit float TIFF", _damage("planned/004.png", "float-tiff"), R, "dropped", ["planned/004.tif", "8 or 16 bit"]),
    ("corrupt JPEG data", _damage("planned/004.png", "jpeg-corrupt"), R, "dropped", ["planned/004.jpg", "JPEG"]),
    ("3 GiB sparse file named .png", _damage("planned/004.png", "huge"), R, "dropped", ["larger than any 640x480 image"]),
    ("missing image", _damage("planned/004.png", "missing"), R, "dropped", ["planned/004.png", "no such file"]),
    ("image of the wrong size", _damage("planned/004.png", "wrong-size"), R, "dropped", ["image is 320x240"]),
    ("image path is a folder", _damage("planned/004.png", "dir"), R, "dropped", ["not a regular file"]),
    ("image symlink out of the folder", _damage("planned/004.png", "symlink-out"), R, "refused",
     ["frames[1]", "resolves outside the dataset folder"]),
]

CLI = [
    ("run --out empty", None, ["run", "{ds}", "--out", ""], "refused", ["--out is empty"]),
    ("run --out inside the dataset", None, ["run", "{ds}", "--out", "{ds}/out"], "refused", ["inside the input dataset"]),
    ("run --sensors bogus", None, R + ["--sensors", "lidar"], "refused", ["unknown sensor 'lidar'"]),
    ("run --depth bad", None, R + ["--depth", "sonar"], "refused", ["argument --depth", "invalid choice"]),
    ("run missing dataset", None, ["run", "{ds}/nope", "--out", "{out}"], "refused", ["no such dataset folder"]),
    ("run a file that is not dataset.json", None, ["run", "{ds}/planned/000.png", "--out", "{out}"], "refused",
     ["not a dataset folder"]),
    ("run --max-frames 5", None, R + ["--max-frames", "5"], "refused", ["12 frames exceed the cap of 5"]),
    ("run --max-frames 0", None, R + ["--max-frames", "0"], "refused", ["argument --max-frames", "must be a whole number >= 1, got '0'"]),
    ("run no arguments", None, ["run"], "refused", ["required: dataset"]),
    ("unknown command", None, ["calibrate"], "refused", ["invalid choice"]),
    ("validate a missing folder", None, ["validate", "{ds}/nope"], "refused", ["no such dataset folder"]),
    ("validate --max-frames 5", None, ["validate", "{ds}", "--max-frames", "5"], "refused", ["exceed the cap of 5"]),
    ("validate unknown key", _set("extra", 1), ["validate", "{ds}", "--json"], "refused", ["unknown key 'extra'"]),
    ("export --format bad", None, ["export", "{res}", "--format", "xml"], "refused", ["--format", "invalid choice"]),
    ("export missing result", None, ["export", "{ds}/result.json", "--format", "csv"], "refused", ["no such result file"]),
    ("export --out the result itself", None, ["export", "{res}", "--format", "csv", "--out", "{res}"], "refused",
     ["result file itself"]),
    ("export sensors.fused a string", "res:sensors.fused", ["export", "{res}", "--format", "yaml"], "refused",
     ["field 'sensors.fused'", "expected an object"]),
    ("export --out inside the dataset", None, ["export", "{res}", "--format", "csv", "--out", "{ds}/base.csv"], "refused",
     ["inside the input dataset"]),
    ("replan --out inside the dataset", None, ["replan", "{res}", "--dataset", "{ds}", "--out", "{ds}/rp"], "refused",
     ["--out", "inside the input dataset"]),
    ("replan --out inside the result's dataset", None, ["replan", "{res}", "--out", "{ds}/rp"], "refused",
     ["inside the input dataset"]),
    ("replan dataset not found, no preset", "res:dataset", ["replan", "{res}", "--out", "{out}"], "refused",
     ["field 'dataset'", "cannot be found", "no preset fallback"]),
    ("replan --dataset empty", None, ["replan", "{res}", "--dataset", "", "--out", "{out}"], "refused",
     ["--dataset is empty"]),
    ("replan --out empty", None, ["replan", "{res}", "--out", ""], "refused", ["--out is empty"]),
    ("replan --dt 1", None, ["replan", "{res}", "--dt", "1", "--out", "{out}"], "refused", ["argument --dt", "must be a number in (0, 0.001] s"]),
    ("replan --centre letters", None, ["replan", "{res}", "--centre", "a,b,c", "--out", "{out}"], "refused",
     ["--centre must be 3 comma-separated numbers"]),
    ("replan --centre nan", None, ["replan", "{res}", "--centre", "nan,0,0", "--out", "{out}"], "refused", ["--centre"]),
    ("replan sensors.fused a string", "res:sensors.fused", ["replan", "{res}", "--out", "{out}"], "refused",
     ["field 'sensors.fused'"]),
    ("replan result not JSON", "res:garbage", ["replan", "{res}", "--out", "{out}"], "refused", ["not a readable JSON"]),
    ("report sweep of 1e8 levels", None, _report("--sweep", "pixel_std=0.1:3:100000000"), "refused",
     ["100,000,000 levels exceed the cap", "--max-levels"]),
    ("report 1e8 trials", None, _report("--trials", "100000000"), "refused",
     ["beyond the cap", "--max-trials"]),
    ("report --trials 0", None, _report("--trials", "0"), "refused", ["argument --trials", "must be a whole number >= 1"]),
    ("report unreachable scheduler", None, ["report", "--scheduler", "tcp://127.0.0.1:9", "--scheduler-timeout", "0.5",
                                            "--sweep", "pixel_std=0.3", "--trials", "10", "--out", "{out}"], "refused",
     ["--scheduler tcp://127.0.0.1:9", "no dask scheduler answered within 0.5 s"]),
    ("report --scheduler bogus", None, _report("--scheduler", "fast", "--trials", "10"), "refused",
     ["--scheduler 'fast'"]),
    ("report unknown sweep figure", None, _report("--sweep", "colour=1,2"), "refused",
     ["unknown sweep figure 'colour'"]),
    ("report --out empty", None, ["report", "--out", ""], "refused", ["--out is empty"]),
    ("report --out inside its dataset", None, ["report", "--dataset", "{ds}", "--trials", "5", "--out", "{ds}/r"],
     "refused", ["inside the input dataset"]),
    ("report --points nan", None, _report("--points", "nan"), "refused", ["'nan' is not a finite"]),
    ("report a billion grid points", None, _report("--points", "1e9"), "refused",
     ["n_points level 1e+09 is outside"]),
    ("report an infinite sweep bound", None, _report("--sweep", "pixel_std=1:inf:3"), "refused",
     ["'inf' is not a finite number"]),
    ("report displacement 1e308", None, _report("--sweep", "displacement=1e308"), "refused",
     ["displacement level 1e+308 is outside"]),
    ("report --seed -1", None, _report("--seed", "-1"), "refused",
     ["argument --seed", "must be a whole number >= 0"]),
    ("generate OUT empty", None, ["generate", ""], "refused", ["OUT is empty"]),
    ("generate a 100000 px image", None, ["generate", "{out}", "--image-size", "100000", "100000"], "refused",
     ["--image-size", "renderer's largest image side"]),
    ("generate --joint-std inf", None, ["generate", "{out}", "--joint-std", "inf"], "refused",
     ["argument --joint-std", "must be a finite number"]),
    ("generate a million points", None, ["generate", "{out}", "--points", "1000000"], "refused",
     ["exceed the dataset cap"]),
    ("generate --seed -5", None, ["generate", "{out}", "--seed", "-5"], "refused",
     ["argument --seed", "must be a whole number >= 0"]),
    ("diagnose --out inside the dataset", None, ["diagnose", "{ds}", "--out", "{ds}/d"], "refused",
     ["inside the input dataset"]),
    ("diagnose --out empty", None, ["diagnose", "{ds}", "--out", ""], "refused", ["--out is empty"]),
    ("diagnose no arguments", None, ["diagnose"], "refused", ["required: dataset"]),
    ("diagnose-suite no arguments", None, ["diagnose-suite"], "refused", ["required: --out"]),
    ("dotgrid no arguments", None, ["dotgrid"], "refused", ["required"]),
    ("generate existing folder", None, ["generate", "{ds}"], "refused", ["exists; pass --overwrite"]),
    ("generate --points 0", None, ["generate", "{out}", "--points", "0"], "refused", ["points"]),
    ("generate --displacement letters", None, ["generate", "{out}", "--displacement", "a,b"], "refused",
     ["--displacement must be 6 comma-separated numbers"]),
    ("demo --out empty", None, ["demo", "--out", ""], "refused", ["--out is empty"]),
    ("demo --out inside the demo", None, ["demo", "--out", str(DEMO / "out")], "refused", ["inside the input dataset"]),
    ("import without images", None, ["import", "{out}", "--camera", "c.yaml", "--camera-pose", "p.yaml", "--dh", "d.csv",
                                     "--target", "sphere", "--radius", "12"], "refused", ["give the images as"]),
    ("import --radius negative", None, ["import", "{out}", "--planned", "{ds}/planned", "--actual", "{ds}/actual",
                                        "--camera", "c.yaml", "--camera-pose", "p.yaml", "--dh", "d.csv",
                                        "--target", "sphere", "--radius", "-1"], "refused",
     ["argument --radius", "must be a number in (0, 1000] mm"]),
    ("import OUT inside the images", None, ["import", "{ds}/planned/x", "--planned", "{ds}/planned", "--actual",
                                            "{ds}/actual", "--camera", "c.yaml", "--camera-pose", "p.yaml", "--dh",
                                            "d.csv", "--target", "sphere", "--radius", "12"], "refused",
     ["inside the input folder"]),
    ("import camera file missing", None, ["import", "{out}", "--planned", "{ds}/planned", "--actual", "{ds}/actual",
                                          "--camera", "{ds}/none.yaml", "--camera-pose", "p.yaml", "--dh", "d.csv",
                                          "--target", "sphere", "--radius", "12"], "refused",
     ["none.yaml", "no such camera file"]),
]

# every numeric flag of every command: negative, zero, NaN, infinity, huge, refused at parsing naming the flag
RP = ["replan", "{res}", "--out", "{out}"]
FLAGS = [
    ("run --out an existing file", None, ["run", "{ds}", "--out", "{res}"], "refused",
     ["--out", "is an existing file", "--out must be a folder"]),
    ("run --out under an existing file", None, ["run", "{ds}", "--out", "{res}/sub"], "refused",
     ["--out", "lies under", "an existing file", "must be a folder"]),
    ("replan --out an existing file", None, ["replan", "{res}", "--out", "{res}"], "refused",
     ["--out", "is an existing file"]),
    ("diagnose --out an existing file", None, ["diagnose", "{ds}", "--out", "{res}"], "refused",
     ["--out", "is an existing file"]),
    ("run --max-frames -5", None, R + ["--max-frames", "-5"], "refused", ["argument --max-frames", ">= 1"]),
    ("validate --max-frames 1e3", None, ["validate", "{ds}", "--max-frames", "1e3"], "refused",
     ["argument --max-frames", "expected a whole number"]),
    ("diagnose --seed -1", None, ["diagnose", "{ds}", "--seed", "-1"], "refused",
     ["argument --seed", "must be a whole number >= 0, got '-1'"]),
    ("diagnose --seed 1.5", None, ["diagnose", "{ds}", "--seed", "1.5"], "refused",
     ["argument --seed", "expected a whole number"]),
    ("diagnose-suite --seed -2", None, ["diagnose-suite", "--out", "{out}", "--seed", "-2"], "refused",
     ["argument --seed", "must be a whole number >= 0"]),
    ("diagnose-suite --workers 0", None, ["diagnose-suite", "--out", "{out}", "--workers", "0"], "refused",
     ["argument --workers", "in [1, 64]"]),
    ("diagnose-suite --workers 100000", None, ["diagnose-suite", "--out", "{out}", "--workers", "100000"], "refused",
     ["argument --workers", "in [1, 64]"]),
    ("dotgrid --seed -3", None, ["dotgrid", "{ds}", "--out", "{out}", "--seed", "-3"], "refused",
     ["argument --seed", ">= 0"]),
    ("replan --t-end -1", None, RP + ["--t-end", "-1"], "refused", ["argument --t-end", "in (0, 600] s, got '-1'"]),
    ("replan --t-end 0", None, RP + ["--t-end", "0"], "refused", ["argument --t-end"]),
    ("replan --t-end nan", None, RP + ["--t-end", "nan"], "refused", ["argument --t-end", "finite"]),
    ("replan --t-end 1e9", None, RP + ["--t-end", "1e9"], "refused", ["argument --t-end", "in (0, 600] s"]),
    ("replan --sample-dt -1", None, RP + ["--sample-dt", "-1"], "refused", ["argument --sample-dt", ">= 0 s"]),
    ("replan --sample-dt inf", None, RP + ["--sample-dt", "inf"], "refused", ["argument --sample-dt", "finite"]),
    ("replan --dt 0", None, RP + ["--dt", "0"], "refused", ["argument --dt", "(0, 0.001]"]),
    ("replan --horizon 0", None, RP + ["--horizon", "0"], "refused", ["argument --horizon", "(0, 600] s"]),
    ("replan --horizon 1e300", None, RP + ["--horizon", "1e300"], "refused", ["argument --horizon"]),
    ("replan --intervals 0", None, RP + ["--intervals", "0"], "refused", ["argument --intervals", "[1, 1000]"]),
    ("replan --intervals a billion", None, RP + ["--intervals", "1000000000"], "refused", ["argument --intervals"]),
    ("replan --centre 1e308", None, RP + ["--centre", "1e308,0,0"], "refused", ["--centre", "workspace bound"]),
    ("report --trials 1.5", None, _report("--trials", "1.5"), "refused",
     ["argument --trials", "expected a whole number"]),
    ("report --chunk-size 0", None, _report("--chunk-size", "0"), "refused",
     ["argument --chunk-size", ">= 1"]),
    ("report --reference-trials -1", None, _report("--reference-trials", "-1"), "refused",
     ["argument --reference-trials", ">= 0"]),
    ("report --max-levels 0", None, _report("--max-levels", "0"), "refused",
     ["argument --max-levels", ">= 1"]),
    ("report --max-trials -1", None, _report("--max-trials", "-1"), "refused",
     ["argument --max-trials", ">= 1"]),
    ("report --scheduler-timeout nan", None, _report("--scheduler-timeout", "nan"), "refused",
     ["argument --scheduler-timeout", "finite"]),
    ("report --scheduler-timeout 0", None, _report("--scheduler-timeout", "0"), "refused",
     ["argument --scheduler-timeout", "(0, 3600] s"]),
    ("generate --pixel-std -1", None, ["generate", "{out}", "--pixel-std", "-1"], "refused",
     ["argument --pixel-std", "in [0, 50] px"]),
    ("generate --pixel-std 1e6", None, ["generate", "{out}", "--pixel-std", "1e6"], "refused",
     ["argument --pixel-std", "in [0, 50] px"]),
    ("generate --radius 0", None, ["generate", "{out}", "--radius", "0"], "refused", ["argument --radius", "(0, 1000] mm"]),
    ("generate --image-noise-std nan", None, ["generate", "{out}", "--image-noise-std", "nan"], "refused",
     ["argument --image-noise-std", "finite"]),
    ("generate --image-size 0 480", None, ["generate", "{out}", "--image-size", "0", "480"], "refused",
     ["argument --image-size", ">= 16"]),
    ("generate --intrinsics zero", None, ["generate", "{out}", "--intrinsics", "0,0,0,0"], "refused",
     ["--intrinsics 0,0,0,0", "fx = 0 px is implausible"]),
    ("generate --displacement 1e308", None, ["generate", "{out}", "--displacement", "1e308,0,0,0,0,0"], "refused",
     ["--displacement", "workspace bound"]),
    ("generate --displacement in degrees", None, ["generate", "{out}", "--displacement", "0,0,0,20,0,0"], "refused",
     ["--displacement", "beyond 2 pi"]),
    ("import --time-tolerance -1", None, ["import", "{out}", "--time-tolerance", "-1"], "refused",
     ["argument --time-tolerance", ">= 0 s"]),
    ("import --pixel-std nan", None, ["import", "{out}", "--pixel-std", "nan"], "refused",
     ["argument --pixel-std", "finite"]),
]

CATALOGUE = MANIFEST + NUMBERS + IMAGES + CLI + FLAGS


def _result_copy(res: Path, ds: Path, how: str | None, tmp: Path) -> Path:
    """A copy of ``result.json`` that names the case's dataset copy, broken as ``how`` says."""
    doc = json.loads(res.read_text())
    doc["dataset"] = str(ds)
    (tmp / "r").mkdir()
    text = json.dumps(doc)
    if how == "sensors.fused":
        doc["sensors"]["fused"] = "yes"
        text = json.dumps(doc)
    elif how == "dataset":
        doc["dataset"] = "somewhere/else"
        text = json.dumps(doc)
    elif how == "garbage":
        text = "{not json"
    (tmp / "r" / "result.json").write_text(text)
    return tmp / "r" / "result.json"


@pytest.mark.parametrize("name,breakage,argv,expect,needles", CATALOGUE, ids=[c[0] for c in CATALOGUE])
def test_catalogue(tmp_path, base, result, name, breakage, argv, expect, needles):
    ds = Path(shutil.copytree(base, tmp_path / "ds", symlinks=True))
    res = _result_copy(result, ds, breakage.split(":", 1)[1] if isinstance(breakage, str) else None, tmp_path)
    if breakage is not None and not isinstance(breakage, str):
        breakage(ds)
    inputs = {"ds": tree_hash(ds), "res": tree_hash(res.parent)}
    out = tmp_path / "out"
    args = [a.format(ds=ds, out=out, res=res) if isinstance(a, str) else a for a in argv]
    t0 = time.perf_counter()
    rc, stdout, stderr = basecal(*args, cwd=tmp_path)
    elapsed = time.perf_counter() - t0
    assert elapsed < CASE_TIME_LIMIT_S, f"{name}: {elapsed:.1f} s"
    assert "Traceback" not in stderr and "Traceback" not in stdout, stderr
    assert tree_hash(ds) == inputs["ds"] and tree_hash(res.parent) == inputs["res"], "an input was modified"
    if expect == "refused":
        if args[0] == "validate" and rc == 1:  # validate's refusal is its problem table
            text = stdout
        else:
            text = assert_refused((rc, stdout, stderr))
            assert not out.exists(), "a refused command wrote its output"
        for n in needles:
            assert n in text, (n, text)
    else:
        assert rc in (0, 3), (rc, stderr)
        assert all(ln.startswith(("basecal: warning", "WARNING")) for ln in stderr.splitlines()), stderr
        for n in needles if expect == "accepted" else ():
            assert n in stdout + stderr, (n, stdout)
        if expect == "dropped":
            doc = json.loads((out / "result.json").read_text())
            listed = json.dumps(doc["frames"]["rejected"])
            assert doc["frames"]["rejected"], "the bad frame is not listed"
            for n in needles:
                assert n in listed, (n, listed)


def test_catalogue_counts(capsys):
    """At least 60 hostile inputs, across manifest, numbers, images and every command's CLI."""
    counts = {k: sum(1 for c in CATALOGUE if c[3] == k) for k in ("refused", "dropped", "accepted")}
    commands = {c[2][0] for c in CLI}
    assert len(CATALOGUE) >= 60 and min(len(MANIFEST), len(NUMBERS), len(IMAGES), len(CLI)) >= 10
    assert commands >= {"run", "validate", "export", "replan", "report", "generate", "demo", "import", "diagnose",
                        "diagnose-suite", "dotgrid"}
    with capsys.disabled():
        print(f"\nhostile catalogue: {len(CATALOGUE)} tried: {counts['refused']} refused cleanly, "
              f"{counts['dropped']} dropped and listed, {counts['accepted']} accepted")


# --------------------------------------------------------------------------- classes tested on their own


def test_no_timing_gives_byte_identical_results(base, tmp_path):
    for k in (1, 2):
        rc, _, err = basecal("run", base, "--out", tmp_path / f"o{k}", "--no-timing", "--quiet")
        assert rc in (0, 3), err
    a, b = (tmp_path / "o1" / "result.json").read_bytes(), (tmp_path / "o2" / "result.json").read_bytes()
    assert a == b and json.loads(a)["timing_s"] == {}


def test_result_dataset_path_resolves_from_another_folder(base, result, tmp_path):
    """replan from another working folder finds the result's own dataset (no preset robot)."""
    rc, out, err = basecal("replan", result, "--mode", "none", "--t-end", "0.05", "--no-plots",
                           "--out", tmp_path / "rp", cwd=tmp_path)
    assert rc == 0, err
    summary = json.loads((tmp_path / "rp" / "summary.json").read_text())
    assert summary["robot"] == f"dataset {base}"


def test_corrupt_png_prints_nothing_from_libpng(base, tmp_path):
    """A damaged image costs its frame; the codec's complaints do not reach the terminal."""
    ds = Path(shutil.copytree(base, tmp_path / "ds"))
    _damage("planned/004.png", "flip")(ds)
    _damage("actual/004.png", "truncate")(ds)
    env = dict(os.environ, PYOPENGL_PLATFORM="egl")
    env.pop("BASECAL_DEBUG", None)
    p = subprocess.run([sys.executable, "-m", "synth.app.cli", "run", str(ds), "--out", str(tmp_path / "o"), "--quiet"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode in (0, 3) and p.stderr == "", p.stderr


def test_ctrl_c_during_a_local_dask_report_is_one_line(tmp_path):
    """SIGINT while LocalCluster workers run: exit 130, "basecal: interrupted", no worker traceback."""
    env = dict(os.environ)
    env.pop("BASECAL_DEBUG", None)
    cmd = [sys.executable, "-m", "synth.app.cli", "report", "--scheduler", "local", "--sweep", "pixel_std=0.1:3:8",
           "--trials", "200000", "--max-trials", "10000000", "--out", str(tmp_path / "rep")]
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(8.0)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, (p.returncode, err)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.strip().splitlines()[-1] == "basecal: interrupted", err
    assert not (tmp_path / "rep").exists()

"""``basecal import``: the demo dataset written out as a real rig records it, imported back.

The tests write ``datasets/demo`` as images + a joints log + camera intrinsics
(OpenCV ``FileStorage`` or ROS ``camera_info``) + ``T_base_camera`` YAML + a
URDF (or a DH table) and check that ``import`` then ``run`` give the demo's
``T_planned_actual``; then every bad input of each format gives exit status 2
and one line naming the file and the field, with nothing written and the
sources unchanged.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import DEMO, assert_ok, assert_refused, basecal, tree_hash
from pipeline.io import importers as imp
from pipeline.io.dataset import DatasetWarning, load_dataset
from rig_helpers import write_rig_files

#: Imported vs original dataset, same estimator: the camera and encoder estimates agree to this
#: (entries of T_planned_actual, mm and rotation entries), and so does every estimate when the
#: robot is the same DH table.
SAME_T_TOL = 1e-9
#: The fused estimate of a URDF robot vs the same arm's DH rows (the FK differ by ~1e-13 mm): the
#: fused estimate is the filter's objective solved in one batch, so it agrees as the others do.
URDF_FUSED_TOL_MM = SAME_T_TOL
URDF_FUSED_TOL_ROT = 1e-11
#: Demo grid points kept for the fast import tests.
FEW_POINTS = (0, 4, 8, 10, 13, 17)


def _run(path):
    from pipeline.run import run_pipeline

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        return run_pipeline(path)


@pytest.fixture(scope="module")
def demo_result():
    return _run(DEMO)


@pytest.fixture(scope="module", autouse=True)
def _demo_untouched():
    before = tree_hash(DEMO)
    yield
    assert tree_hash(DEMO) == before


def _import_args(files: dict, out: Path, *extra) -> list:
    args = ["import", out, "--planned", files["planned"], "--actual", files["actual"],
            "--camera", files["camera"], "--camera-pose", files["camera_pose"], "--target", "sphere",
            "--radius", "12", "--pixel-std", "0.3", "--joint-std", "2e-4"]
    if "joints" in files:
        args += ["--joints", files["joints"]]
    if "urdf" in files:
        args += ["--urdf", files["urdf"], "--tip", "flange"]
    else:
        args += ["--dh", files["dh"]]
    return args + list(extra)


def _T(result, sensor):
    return np.asarray(result.sensors[sensor]["T_planned_actual"], float)


@pytest.mark.parametrize("camera,joints", [("opencv", "csv"), ("ros", "jsonl")])
def test_import_then_run_gives_the_demo_estimate(tmp_path, demo_result, camera, joints):
    files = write_rig_files(DEMO, tmp_path / "rig", camera=camera, joints=joints)
    before = tree_hash(tmp_path / "rig")
    out = assert_ok(basecal(*_import_args(files, tmp_path / "ds")))
    assert "36 frames (36 images, 36 joint readings" in out
    assert tree_hash(tmp_path / "rig") == before  # sources only read
    r = _run(tmp_path / "ds")
    for sensor in ("camera", "encoders"):
        np.testing.assert_allclose(_T(r, sensor), _T(demo_result, sensor), rtol=0, atol=SAME_T_TOL)
    d = np.abs(_T(r, "fused") - _T(demo_result, "fused"))
    assert d[:3, 3].max() < URDF_FUSED_TOL_MM and d[:3, :3].max() < URDF_FUSED_TOL_ROT


def test_import_with_a_dh_table_gives_the_demo_estimate_to_1e9(tmp_path, demo_result):
    files = write_rig_files(DEMO, tmp_path / "rig", camera="ros", robot="dh")
    assert_ok(basecal(*_import_args(files, tmp_path / "ds")))
    r = _run(tmp_path / "ds")
    for sensor in ("camera", "encoders", "fused"):
        np.testing.assert_allclose(_T(r, sensor), _T(demo_result, sensor), rtol=0, atol=SAME_T_TOL)


def test_imported_dataset_is_a_valid_copy(tmp_path):
    files = write_rig_files(DEMO, tmp_path / "rig", points=FEW_POINTS)
    res = basecal(*_import_args(files, tmp_path / "ds", "--json"))
    doc = json.loads(assert_ok(res))
    assert doc["ok"] and doc["frames"] == 12 and doc["matched_by"] == "name"
    ds = load_dataset(tmp_path / "ds")
    demo = load_dataset(DEMO, check_images=False)
    np.testing.assert_array_equal(ds.camera.K, demo.camera.K)
    np.testing.assert_allclose(ds.camera.T_base_camera, demo.camera.T_base_camera, rtol=0, atol=1e-12)
    for f in ds.frames:
        src = next(g for g in demo.frames if g.session == f.session and Path(g.image).name == Path(f.image).name)
        assert (ds.root / f.image).read_bytes() == demo.image_path(src).read_bytes()
        np.testing.assert_array_equal(f.joints, src.joints)
    assert ds.robot.urdf == "robot/robot.urdf" and ds.robot.tip == "flange"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "rig"]  # no temporary leftovers


def test_link_hard_links_the_images(tmp_path):
    files = write_rig_files(DEMO, tmp_path / "rig", points=FEW_POINTS)
    assert_ok(basecal(*_import_args(files, tmp_path / "ds", "--link", "--quiet")))
    src = files["planned"] / "000.png"
    assert os.path.samefile(src, tmp_path / "ds" / "planned" / "000.png")


def test_match_by_index_positional_csv_and_deg(tmp_path, demo_result):
    files = write_rig_files(DEMO, tmp_path / "rig", points=FEW_POINTS)
    rows = [ln.split(",")[1:] for ln in files["joints"].read_text().splitlines()[1:]]
    pos = tmp_path / "rig" / "positional.csv"
    pos.write_text("\n".join(",".join(repr(float(v) * 180 / np.pi) for v in r) for r in rows) + "\n")
    files["joints"] = pos
    assert_ok(basecal(*_import_args(files, tmp_path / "ds", "--match", "index", "--joint-unit", "deg")))
    ds = load_dataset(tmp_path / "ds")
    demo = {(f.session, Path(f.image).name): f.joints for f in load_dataset(DEMO, check_images=False).frames}
    for f in ds.frames:
        np.testing.assert_allclose(f.joints, demo[(f.session, Path(f.image).name)], rtol=0, atol=1e-12)


def test_match_by_time_and_table_of_one_folder(tmp_path):
    files = write_rig_files(DEMO, tmp_path / "rig", points=FEW_POINTS)
    one = tmp_path / "rig" / "all"
    one.mkdir()
    table, log = ["image,session,point,time"], ["time,joint1,joint2,joint3,joint4,joint5,joint6"]
    demo = load_dataset(DEMO, check_images=False)
    for k, f in enumerate(f for f in demo.frames if f.point in FEW_POINTS):
        name = f"{f.session[0]}{f.point:02d}.png"
        shutil.copyfile(demo.image_path(f), one / name)
        table.append(f"{name},{f.session},{f.point},{10.0 * k:.3f}")
        log.append(f"{10.0 * k + 0.01:.3f}," + ",".join(map(repr, map(float, f.joints))))
    (tmp_path / "rig" / "table.csv").write_text("\n".join(table) + "\n")
    (tmp_path / "rig" / "log.csv").write_text("\n".join(log) + "\n")
    args = ["import", tmp_path / "ds", "--images", one, "--table", tmp_path / "rig" / "table.csv",
            "--joints", tmp_path / "rig" / "log.csv", "--camera", files["camera"], "--camera-pose",
            files["camera_pose"], "--urdf", files["urdf"], "--tip", "flange", "--target", "sphere", "--radius", "12"]
    out = assert_ok(basecal(*args))
    assert "matched to images by time" in out
    ds = load_dataset(tmp_path / "ds")
    assert len(ds.pairs()) == len(FEW_POINTS) and all(f.joints is not None for f in ds.frames)
    # beyond the tolerance: refused, naming the image and the nearest reading
    res = basecal(*args[:1], tmp_path / "ds2", *args[2:], "--time-tolerance", "0.001")
    assert_refused(res, "p00.png", "field 'time'", "no joint reading within 0.001 s", "log.csv row 2")
    assert not (tmp_path / "ds2").exists()


# --------------------------------------------------------------------------- bad inputs, one format at a time


def _opencv(fields: dict) -> str:
    lines = ["%YAML:1.0", "---"]
    for k, v in fields.items():
        if isinstance(v, tuple):
            rows, cols, data = v
            lines.append(f"{k}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {', '.join(map(str, data))} ]")
        else:
            lines.append(f"{k}: {v}")
    return "\n".join(lines) + "\n"


GOOD_CV = {"image_width": 640, "image_height": 480, "camera_matrix": (3, 3, [800, 0, 319.5, 0, 800, 239.5, 0, 0, 1]),
           "distortion_coefficients": (1, 5, [0, 0, 0, 0, 0])}
GOOD_ROS = {"width": 640, "height": 480, "distortion_model": "plumb_bob", "D": [0, 0, 0, 0, 0],
            "K": [800, 0, 319.5, 0, 800, 239.5, 0, 0, 1]}


def _without(d: dict, key: str) -> dict:
    return {k: v for k, v in d.items() if k != key}


# (name, file to replace, its new content, needles of the one-line error)
BAD_SOURCES = [
    ("opencv: no camera_matrix", "camera.yaml", _opencv(_without(GOOD_CV, "camera_matrix")),
     ("camera.yaml", "field 'camera_matrix'", "missing")),
    ("opencv: 2x2 camera_matrix", "camera.yaml", _opencv({**GOOD_CV, "camera_matrix": (2, 2, [1, 0, 0, 1])}),
     ("camera.yaml", "field 'camera_matrix'", "3x3")),
    ("opencv: no image_width", "camera.yaml", _opencv(_without(GOOD_CV, "image_width")),
     ("camera.yaml", "field 'image_width'", "missing")),
    ("opencv: 3 distortion coefficients", "camera.yaml",
     _opencv({**GOOD_CV, "distortion_coefficients": (1, 3, [0, 0, 0])}),
     ("camera.yaml", "field 'distortion_coefficients'", "got 3")),
    ("opencv: not parseable", "camera.yaml", "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n  rows: [\n",
     ("camera.yaml", "not a readable OpenCV FileStorage")),
    ("ros: no K", "camera.yaml", json.dumps(_without(GOOD_ROS, "K")), ("camera.yaml", "field 'K'", "missing")),
    ("ros: K of 8 numbers", "camera.yaml", json.dumps({**GOOD_ROS, "K": GOOD_ROS["K"][:8]}),
     ("camera.yaml", "field 'K'", "expected 9 numbers, got 8")),
    ("ros: unknown distortion model", "camera.yaml", json.dumps({**GOOD_ROS, "distortion_model": "equidistant",
                                                                 "D": [0, 0, 0, 0]}),
     ("camera.yaml", "field 'distortion_model'", "unknown distortion model 'equidistant'")),
    ("ros: plumb_bob with 4 coefficients", "camera.yaml", json.dumps({**GOOD_ROS, "D": [0, 0, 0, 0]}),
     ("camera.yaml", "field 'D'", "5 coefficients, got 4")),
    ("ros: width not a number", "camera.yaml", json.dumps({**GOOD_ROS, "width": "wide"}),
     ("camera.yaml", "field 'width'", "expected a number")),
    ("camera size disagrees with the images", "camera.yaml", json.dumps({**GOOD_ROS, "width": 800}),
     ("planned/000.png", "field 'image'", "expected 800x480")),
    ("pose: no rotation", "camera_pose.yaml", "translation: {x: 0.27, y: 0, z: 0.9}\n",
     ("camera_pose.yaml", "field 'rotation'", "missing")),
    ("pose: not a unit quaternion", "camera_pose.yaml",
     "translation: [0.27, 0, 0.9]\nrotation: {x: 1, y: 0, z: 0, w: 0.5}\n",
     ("camera_pose.yaml", "field 'rotation'", "not a unit quaternion")),
    ("pose: 3x4 matrix", "camera_pose.yaml", "matrix: [[1,0,0,0],[0,-1,0,0],[0,0,-1,0.9]]\n",
     ("camera_pose.yaml", "field 'matrix'", "expected 16 numbers, got 12")),
    ("pose: unknown unit", "camera_pose.yaml", "unit: cm\ntranslation: [27, 0, 90]\nrotation: [1, 0, 0, 0]\n",
     ("camera_pose.yaml", "field 'unit'", "unknown unit 'cm'")),
    ("pose in mm read as metres", "camera_pose.yaml", "translation: [270, 0, 900]\nrotation: [1, 0, 0, 0]\n",
     ("camera_pose.yaml", "field 'translation'", "beyond the workspace bound", "read in m")),
    ("joints: not a number", "joints.csv", "image,joint1,joint2,joint3,joint4,joint5,joint6\n"
                                           "planned/000.png,0.1,abc,0,0,0,0\n",
     ("joints.csv", "row 2", "field 'joint2'", "expected a number, got 'abc'")),
    ("joints: 5 joint columns", "joints.csv", "image,joint1,joint2,joint3,joint4,joint5\nplanned/000.png,0,0,0,0,0\n",
     ("joints.csv", "row 1", "field 'header'", "expected 6 joint values")),
    ("joints: short row", "joints.csv", "image,joint1,joint2,joint3,joint4,joint5,joint6\nplanned/000.png,0,0,0\n",
     ("joints.csv", "row 2", "expected 7 cells")),
    ("joints: unknown image", "joints.csv", "image,joint1,joint2,joint3,joint4,joint5,joint6\n"
                                            "planned/999.png,0,0,0,0,0,0\n",
     ("joints.csv", "row 2", "field 'image'", "no imported image is called 'planned/999.png'")),
    ("joints: image twice", "joints.csv", "image,joint1,joint2,joint3,joint4,joint5,joint6\n"
                                          "planned/000.png,0,0,0,0,0,0\nplanned/000.png,0,0,0,0,0,0\n",
     ("joints.csv", "row 3", "field 'image'", "also has row 2")),
    ("joints: mismatched counts by index", "joints.csv", "0,0,0,0,0,0\n0,0,0,0,0,0\n",
     ("joints.csv", "field 'rows'", "2 joint readings for 12 images")),
    ("joints: degrees given as rad", "joints.csv", "image,joint1,joint2,joint3,joint4,joint5,joint6\n"
                                                   "planned/000.png,10,20,90,0,45,0\n",
     ("joints.csv", "row 2", "field 'joint1'", "degrees?", "--joint-unit deg")),
    ("urdf: tip not a link", "robot.urdf", None, ("robot.urdf", "field '--tip'", "'flange' is not a link")),
    ("urdf: not XML", "robot.urdf", "<robot><link name='flange'>", ("robot.urdf", "not valid XML")),
]


@pytest.mark.parametrize("name,target,content,needles", BAD_SOURCES, ids=[b[0] for b in BAD_SOURCES])
def test_bad_source_is_refused_in_one_line(tmp_path, name, target, content, needles):
    files = write_rig_files(DEMO, tmp_path / "rig", points=FEW_POINTS)
    if target == "robot.urdf" and content is None:
        content = files["urdf"].read_text().replace('"flange"', '"hand"')
    if target == "joints.csv" and name == "joints: mismatched counts by index":
        files["joints"] = tmp_path / "rig" / "joints.csv"
    (tmp_path / "rig" / target).write_text(content)
    if target == "camera.yaml":
        files["camera"] = tmp_path / "rig" / "camera.yaml"
    before = tree_hash(tmp_path / "rig")
    assert_refused(basecal(*_import_args(files, tmp_path / "ds")), *needles)
    assert not (tmp_path / "ds").exists()
    assert tree_hash(tmp_path / "rig") == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig"]  # no temporary leftovers


JSONL_BAD = [
    ('{"image": "planned/000.png", "joints": [0, 0, 0, 0, 0, 0]}\n{not json}\n', ("row 2", "invalid JSON")),
    ('{"image": "planned/000.png", "angles": [0, 0, 0, 0, 0, 0]}\n', ("row 1", "field 'joints'", "missing")),
    ('{"image": "planned/000.png", "name": ["joint1", "joint2", "joint3", "joint4", "joint5", "elbow"], '
     '"position": [0, 0, 0, 0, 0, 0]}\n', ("row 1", "field 'name'", "joint 'joint6'")),
    ('{"image": "planned/000.png", "joints": [0, 0, 0, 0, 0]}\n', ("row 1", "field 'joints'", "expected 6")),
]


@pytest.mark.parametrize("content,needles", JSONL_BAD)
def test_bad_json_lines_refused(tmp_path, content, needles):
    files = write_rig_files(DEMO, tmp_path / "rig", points=FEW_POINTS, joints="jsonl")
    files["joints"].write_text(content)
    assert_refused(basecal(*_import_args(files, tmp_path / "ds")), "joints.jsonl", *needles)
    assert not (tmp_path / "ds").exists()


def test_bad_dh_table_and_image_folders_refused(tmp_path):
    files = write_rig_files(DEMO, tmp_path / "rig", points=FEW_POINTS, robot="dh")
    files["dh"].write_text("a,alpha,offset\n0,0,0\n")
    assert_refused(basecal(*_import_args(files, tmp_path / "ds")), "dh.csv", "row 2", "field 'd'", "missing")
    files = write_rig_files(DEMO, tmp_path / "rig2", points=FEW_POINTS)
    (files["actual"] / "000.png").rename(files["actual"] / "zzz.png")
    os.remove(files["actual"] / "004.png")
    assert_refused(basecal(*_import_args(files, tmp_path / "ds")), "--planned", "6 planned and 5 actual")
    assert not (tmp_path / "ds").exists()


def test_out_inside_or_holding_an_input_refused(tmp_path):
    files = write_rig_files(DEMO, tmp_path / "rig", points=FEW_POINTS)
    before = tree_hash(tmp_path / "rig")
    assert_refused(basecal(*_import_args(files, files["planned"] / "ds")), "OUT", "inside the input folder")
    assert_refused(basecal(*_import_args(files, tmp_path / "rig", "--overwrite")), "OUT", "holds the input")
    assert_refused(basecal(*_import_args(files, "")), "OUT is empty")
    assert tree_hash(tmp_path / "rig") == before


#: Transform read back vs written (metres to mm and rpy to a matrix round), mm and rotation entries.
READ_T_TOL = 1e-12


@pytest.mark.parametrize("form", ["quaternion", "rpy"])
def test_transform_forms_read_the_same(tmp_path, form):
    """xyz + quaternion (ROS order x y z w) and xyz + rpy (ROS fixed axes) in metres, a matrix in mm."""
    files = write_rig_files(DEMO, tmp_path / "rig", points=FEW_POINTS, pose_form=form, pose_unit="m")
    T = imp.read_transform(files["camera_pose"])
    T_demo = load_dataset(DEMO, check_images=False).camera.T_base_camera
    np.testing.assert_allclose(T, T_demo, rtol=0, atol=READ_T_TOL)
    (tmp_path / "m.json").write_text(json.dumps({"T_base_camera": T_demo.tolist(), "unit": "mm"}))
    np.testing.assert_array_equal(imp.read_transform(tmp_path / "m.json"), T_demo)
    stamped = "header: {frame_id: base}\nchild_frame_id: camera\ntransform:\n  translation: {x: 0.27, y: 0.0, z: 0.9}\n" \
              "  rotation: {x: 1.0, y: 0.0, z: 0.0, w: 0.0}\n"
    (tmp_path / "tf.yaml").write_text(stamped)
    np.testing.assert_allclose(imp.read_transform(tmp_path / "tf.yaml"), T_demo, rtol=0, atol=READ_T_TOL)


def test_rpy_is_ros_fixed_axes():
    """R = Rz(yaw) Ry(pitch) Rx(roll): the ZYX intrinsic angles [yaw, pitch, roll] of cameras.transforms."""
    from cameras.transforms import euler_zyx_to_R

    for rpy in ([0.1, 0.2, 0.3], [np.pi - 1e-9, 0.0, 0.0], [0.0, np.pi / 2, 0.0], [1e-12, -1e-12, np.pi]):
        np.testing.assert_allclose(imp.rpy_to_R(rpy), euler_zyx_to_R(rpy[::-1]), rtol=0, atol=1e-15)


EXAMPLE = DEMO.parent / "rig-example"


@pytest.mark.parametrize("camera,joints", [("camera.yaml", "joints.csv"), ("camera_info.yaml", "joints.jsonl")])
def test_worked_example_of_the_docs(tmp_path, camera, joints):
    """docs/your-rig.md: import, validate, run, export on datasets/rig-example."""
    before = tree_hash(EXAMPLE)
    E = EXAMPLE
    assert_ok(basecal("import", tmp_path / "my-rig", "--planned", E / "planned", "--actual", E / "actual",
                      "--joints", E / joints, "--camera", E / camera, "--camera-pose", E / "camera_pose.yaml",
                      "--urdf", E / "robot.urdf", "--tip", "flange", "--target", "sphere", "--radius", "12"))
    out = assert_ok(basecal("validate", tmp_path / "my-rig"))
    assert "valid: 12 frames (12 images, 12 joint readings), pairs: camera 6, encoders 6" in out
    doc = json.loads(assert_ok(basecal("run", tmp_path / "my-rig", "--out", tmp_path / "res", "--json")))
    assert doc["ok"] and doc["source"] == "fused" and doc["frames_used"] == 12
    assert abs(doc["translation_mm"][0] + 10.0) < 1.0 and abs(doc["translation_mm"][1] + 60.0) < 1.0
    urdf = assert_ok(basecal("export", tmp_path / "res" / "result.json", "--format", "urdf"))
    assert '<joint name="planned_base_to_actual_base" type="fixed">' in urdf
    assert tree_hash(EXAMPLE) == before

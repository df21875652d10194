"""Tests of pipeline.io.dataset: loading, validation (one test per refusal), writing."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.io.dataset import (
    BadFrameError,
    Dataset,
    DatasetError,
    DatasetWarning,
    load_dataset,
    load_truth,
    read_image,
    validate_manifest,
)
from pipeline.io.writer import manifest_from_dataset, write_dataset

W, H = 64, 48
DH = [
    {"a": 0.0, "alpha": 1.5707963, "d": 0.0, "offset": 0.0},
    {"a": 279.4, "alpha": 0.0, "d": 0.0, "offset": 0.0},
    {"a": 0.0, "alpha": 1.5707963, "d": 0.0, "offset": 1.5707963},
    {"a": 0.0, "alpha": -1.5707963, "d": 228.6, "offset": 0.0},
    {"a": 0.0, "alpha": 1.5707963, "d": 0.0, "offset": 0.0},
    {"a": 0.0, "alpha": 0.0, "d": 60.0, "offset": 0.0},
]
EYE4 = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
URDF = ("""<?xml version="1.0"?>
<robot name="r"><link name="base"/>""" + "".join(
    f'<link name="l{i}"/><joint name="j{i}" type="revolute"><parent link="{"base" if i == 1 else f"l{i - 1}"}"/>'
    f'<child link="l{i}"/><origin xyz="0 0 0.1"/><axis xyz="0 0 1"/></joint>' for i in range(1, 7))
    + """<link name="tool"/><joint name="jt" type="fixed"><parent link="l6"/><child link="tool"/></joint></robot>
""").encode()


def make_manifest() -> dict:
    """A valid 2 sessions x 3 points manifest (6-row DH robot, 64x48 camera)."""
    frames = []
    for s, session in enumerate(("planned", "actual")):
        for p in range(3):
            frames.append(
                {
                    "session": session,
                    "point": p,
                    "image": f"{session}/{p:03d}.png",
                    "joints": [0.1 * p, 0.2, 0.3 + 0.01 * s, 0.0, 0.5, 0.1 / 3],
                }
            )
    return {
        "format": "basecal-dataset",
        "version": 1,
        "name": "tiny",
        "camera": {
            "image_size": [W, H],
            "K": [[80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 1.0]],
            "dist": [0.0, 0.0, 0.0, 0.0, 0.0],
            "T_base_camera": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 900], [0, 0, 0, 1]],
        },
        "target": {"shape": "sphere", "radius": 12.0, "area_law": {"A0": 18.1, "z0": 400.0}},
        "robot": {"name": "zebra-zero-like", "T_base_link0": EYE4, "dh": copy.deepcopy(DH), "T_flange_tool": EYE4},
        "grid": [[350.0, -100.0, 150.0], [350.0, 0.0, 150.0], [350.0, 100.0, 150.0]],
        "noise": {"pixel_std": 0.5, "joint_std": 0.0005},
        "frames": frames,
    }


def make_image(i: int, dtype=np.uint8, channels: int = 0) -> np.ndarray:
    """A dark image with a bright disc."""
    img = np.full((H, W), 10, dtype=np.uint8)
    cv2.circle(img, (20 + 5 * i, 24), 6, 250, -1)
    if channels:
        img = np.repeat(img[:, :, None], channels, axis=2)
    return img.astype(np.uint16) * 257 if dtype == np.uint16 else img


def make_images(manifest: dict) -> dict:
    return {f["image"]: make_image(i) for i, f in enumerate(manifest["frames"]) if f.get("image")}


def write_raw(folder: Path, manifest: dict | str | None, images: dict | None = None) -> Path:
    """Write a dataset folder by hand (json + cv2.imwrite), bypassing write_dataset."""
    folder.mkdir(parents=True, exist_ok=True)
    if manifest is not None:
        text = manifest if isinstance(manifest, str) else json.dumps(manifest, indent=1)
        (folder / "dataset.json").write_text(text)
    for rel, img in (images or {}).items():
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(folder / rel), img)
    return folder


@pytest.fixture
def valid(tmp_path) -> Path:
    m = make_manifest()
    return write_raw(tmp_path / "ds", m, make_images(m))


def refused(tmp_path, manifest, images=None, *, cls=DatasetError, **kw) -> DatasetError:
    """Write ``manifest`` (and the valid dataset's images) and assert that loading it is refused."""
    if images is None and isinstance(manifest, dict):
        images = make_images(make_manifest())
    folder = write_raw(tmp_path / "bad", manifest, images)
    with pytest.raises(cls) as info:
        load_dataset(folder, **kw)
    return info.value


def assert_names(err: DatasetError, file: str, frame: int | None, field: str | None) -> None:
    """The error carries file, frame and field, and its message names all three."""
    assert isinstance(err, DatasetError) and isinstance(err, ValueError)
    msg = str(err)
    assert err.file == file and msg.startswith(file + ":"), msg
    assert err.frame == frame, msg
    assert err.field == field, msg
    if frame is not None:
        assert f"frames[{frame}]" in msg, msg
        short = field[len(f"frames[{frame}]") :].lstrip(".") if field else None
    else:
        short = field
    if short:
        assert f"field '{short}'" in msg, msg


def tree_hash(folder: Path) -> dict:
    return {
        str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


# --------------------------------------------------------------------------- loading a valid dataset


def test_valid_dataset_loads(valid):
    ds = load_dataset(valid)
    assert isinstance(ds, Dataset)
    assert ds.name == "tiny" and ds.root == valid.absolute()
    assert ds.camera.image_size == (W, H)
    assert ds.camera.K.shape == (3, 3) and ds.camera.K.dtype == np.float64
    assert ds.camera.dist.shape == (5,)
    assert ds.camera.T_base_camera[2, 3] == 900.0
    assert ds.target.shape == "sphere" and ds.target.radius == 12.0
    assert ds.target.area_law.A0 == 18.1 and ds.target.area_law.z0 == 400.0
    assert len(ds.robot.dh) == 6 and ds.robot.dh_table.shape == (6, 4)
    assert ds.robot.urdf is None and ds.n_joints == 6
    np.testing.assert_array_equal(ds.robot.T_base_link0, np.eye(4))
    assert ds.grid.shape == (3, 3)
    assert ds.noise == {"pixel_std": 0.5, "joint_std": 0.0005}
    assert len(ds.frames) == 6 and ds.warnings == () and ds.rejected_frames == ()
    assert [f.index for f in ds.frames_of("actual")] == [3, 4, 5]
    pairs = ds.pairs()
    assert [(p.point, a.point) for p, a in pairs] == [(0, 0), (1, 1), (2, 2)]
    assert all(p.session == "planned" and a.session == "actual" for p, a in pairs)
    assert ds.frames[4].joints.shape == (6,) and ds.frames[4].joints.dtype == np.float64
    assert ds.image_path(ds.frames[0]) == valid.absolute() / "planned/000.png"
    assert ds.manifest["name"] == "tiny"
    with pytest.raises(ValueError):
        ds.frames[0].joints[0] = 1.0  # arrays are read-only: the dataset is frozen
    img = read_image(ds, ds.frames[1])
    assert img.shape == (H, W) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, make_image(1))


def test_optional_fields_default(tmp_path):
    m = make_manifest()
    del m["camera"]["dist"], m["robot"]["T_base_link0"], m["robot"]["T_flange_tool"], m["noise"], m["grid"]
    del m["name"], m["target"]["area_law"]
    m["frames"][0]["image"] = None
    del m["frames"][1]["joints"]
    ds = load_dataset(write_raw(tmp_path / "opt", m, make_images(m)))
    np.testing.assert_array_equal(ds.camera.dist, np.zeros(5))
    np.testing.assert_array_equal(ds.robot.T_flange_tool, np.eye(4))
    assert ds.grid is None and ds.target.area_law is None and ds.name == "opt"
    assert ds.noise == {"pixel_std": None, "joint_std": None}
    assert ds.frames[0].image is None and ds.frames[1].joints is None


def test_16bit_and_colour_images_read(tmp_path):
    m = make_manifest()
    images = make_images(m)
    images["planned/000.png"] = make_image(0, np.uint16)
    images["planned/001.png"] = make_image(1, channels=3)
    m["frames"][2]["image"] = "planned/002.tif"
    images["planned/002.tif"] = make_image(2, np.uint16)
    del images["planned/002.png"]
    ds = load_dataset(write_raw(tmp_path / "x", m, images))
    assert read_image(ds, ds.frames[0]).dtype == np.uint16
    assert read_image(ds, ds.frames[1]).shape == (H, W, 3)
    np.testing.assert_array_equal(read_image(ds, ds.frames[2]), make_image(2, np.uint16))


def test_urdf_robot_loads(tmp_path):
    m = make_manifest()
    m["robot"] = {"name": "u", "urdf": "robot/r.urdf", "tip": "tool"}
    folder = write_raw(tmp_path / "u", m, make_images(m))
    (folder / "robot").mkdir()
    (folder / "robot/r.urdf").write_bytes(URDF)
    ds = load_dataset(folder)
    assert ds.robot.dh is None and ds.robot.urdf == "robot/r.urdf" and ds.robot.tip == "tool"
    assert ds.n_joints == 6


# --------------------------------------------------------------------------- refusals, one test each


def test_refuses_missing_folder(tmp_path):
    with pytest.raises(DatasetError) as info:
        load_dataset(tmp_path / "nowhere")
    assert_names(info.value, str(tmp_path / "nowhere"), None, None)


def test_refuses_missing_manifest(tmp_path):
    e = refused(tmp_path, None)
    assert_names(e, "dataset.json", None, None)
    assert "missing" in str(e)


def test_refuses_invalid_json_with_line_and_column(tmp_path):
    e = refused(tmp_path, '{\n "format": "basecal-dataset",\n "version": 1\n "camera": {}\n}')
    assert_names(e, "dataset.json", None, None)
    assert (e.line, e.column) == (4, 2)
    assert "line 4, column 2" in str(e) and "invalid JSON" in str(e)


def test_refuses_unknown_format(tmp_path):
    m = make_manifest()
    m["format"] = "other-dataset"
    assert_names(refused(tmp_path, m), "dataset.json", None, "format")


def test_refuses_unknown_version(tmp_path):
    m = make_manifest()
    m["version"] = 2
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", None, "version")
    assert "2" in str(e)


@pytest.mark.parametrize(
    "path",
    [
        "format",
        "version",
        "camera",
        "camera.image_size",
        "camera.K",
        "camera.T_base_camera",
        "target",
        "target.shape",
        "target.radius",
        "robot",
        "robot.dh",  # a robot with neither dh nor urdf
        "frames",
        "frames[2].session",
        "frames[2].point",
    ],
)
def test_refuses_missing_required_field(tmp_path, path):
    m = make_manifest()
    if path.startswith("frames["):
        del m["frames"][2][path.split(".")[1]]
        frame = 2
    else:
        obj, *rest = path.split(".")
        if rest:
            del m[obj][rest[0]]
        else:
            del m[obj]
        frame = None
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", frame, path)
    assert "missing" in str(e)


@pytest.mark.parametrize(
    "path, value",
    [
        ("camera.K", [[80.0, 0.0, 31.5], [0.0, 80.0, 23.5]]),
        ("camera.T_base_camera", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        ("robot.T_flange_tool", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]),
        ("grid", [[350.0, 0.0], [350.0, 10.0]]),
        ("grid", [[350.0, 0.0, 1.0], [350.0, 10.0]]),
    ],
)
def test_refuses_wrong_matrix_shape(tmp_path, path, value):
    m = make_manifest()
    obj, *rest = path.split(".")
    if rest:
        m[obj][rest[0]] = value
    else:
        m[obj] = value
    assert_names(refused(tmp_path, m), "dataset.json", None, path)


@pytest.mark.parametrize(
    "K",
    [
        [[-80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 1.0]],
        [[80.0, 0.0, 31.5], [0.0, 0.0, 23.5], [0.0, 0.0, 1.0]],
        [[80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 2.0]],
        [[80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.1, 0.0, 1.0]],
    ],
)
def test_refuses_K_not_a_camera_matrix(tmp_path, K):
    m = make_manifest()
    m["camera"]["K"] = K
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", None, "camera.K")
    assert "camera matrix" in str(e)


@pytest.mark.parametrize("n", [0, 3, 6, 7, 13])
def test_refuses_dist_count(tmp_path, n):
    m = make_manifest()
    m["camera"]["dist"] = [0.0] * n
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", None, "camera.dist")


@pytest.mark.parametrize("n", [4, 5, 8, 12, 14])
def test_accepts_dist_counts(tmp_path, n):
    m = make_manifest()
    m["camera"]["dist"] = [0.01] * n
    assert load_dataset(write_raw(tmp_path / "d", m, make_images(m))).camera.dist.shape == (n,)


@pytest.mark.parametrize(
    "path, T, says",
    [
        ("camera.T_base_camera", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 900], [0, 0, 0, 1]], "det(R)"),
        ("robot.T_base_link0", [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "orthonormal"),
        ("robot.T_flange_tool", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "last row"),
    ],
)
def test_refuses_non_rigid_transform(tmp_path, path, T, says):
    m = make_manifest()
    obj, key = path.split(".")
    m[obj][key] = T
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", None, path)
    assert "is not rigid" in str(e) and says in str(e)  # cameras.transforms.check_rigid's message


def test_refuses_nan_in_a_matrix(tmp_path):
    m = make_manifest()
    text = json.dumps(m).replace('"K": [[80.0', '"K": [[NaN')  # Python's json reads NaN literals
    e = refused(tmp_path, text, make_images(m))
    assert_names(e, "dataset.json", None, "camera.K")
    assert "NaN or infinity" in str(e) and "[0][0]" in str(e)


def test_refuses_infinity_in_a_scalar(tmp_path):
    m = make_manifest()
    m["target"]["radius"] = float("inf")
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", None, "target.radius")


def test_refuses_nan_joints_naming_the_frame(tmp_path):
    m = make_manifest()
    m["frames"][4]["joints"][2] = float("nan")
    e = refused(tmp_path, m, cls=BadFrameError)
    assert_names(e, "dataset.json", 4, "frames[4].joints")
    assert "(actual, point 1)" in str(e) and "NaN" in str(e)


def test_refuses_unknown_session(tmp_path):
    m = make_manifest()
    m["frames"][1]["session"] = "moved"
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", 1, "frames[1].session")
    assert "'moved'" in str(e)


def test_refuses_duplicate_session_point(tmp_path):
    m = make_manifest()
    m["frames"][2]["point"] = 1
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", 2, "frames[2].point")
    assert "duplicate" in str(e) and "frames[1]" in str(e)


def test_refuses_negative_point(tmp_path):
    m = make_manifest()
    m["frames"][0]["point"] = -1
    assert_names(refused(tmp_path, m), "dataset.json", 0, "frames[0].point")


@pytest.mark.parametrize("point", [1.5, "1", True])
def test_refuses_non_integer_point(tmp_path, point):
    m = make_manifest()
    m["frames"][0]["point"] = point
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", 0, "frames[0].point")
    assert "integer" in str(e)


def test_refuses_point_beyond_grid(tmp_path):
    m = make_manifest()
    m["grid"] = m["grid"][:2]
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", 2, "frames[2].point")
    assert "beyond the grid" in str(e)


def test_refuses_image_of_wrong_size(tmp_path):
    m = make_manifest()
    images = make_images(m)
    images["actual/001.png"] = np.zeros((H, W + 2), np.uint8)
    e = refused(tmp_path, m, images, cls=BadFrameError)
    assert_names(e, "actual/001.png", 4, "frames[4].image")
    assert "66x48" in str(e) and "64x48" in str(e)


@pytest.mark.parametrize("damage", ["missing", "empty", "truncated", "corrupt", "not-an-image", "truncated-jpeg"])
def test_refuses_missing_or_unreadable_image(tmp_path, damage):
    m = make_manifest()
    folder = write_raw(tmp_path / "bad", m, make_images(m))
    p = folder / "planned/001.png"
    data = p.read_bytes()
    if damage == "missing":
        p.unlink()
    elif damage == "empty":
        p.write_bytes(b"")
    elif damage == "truncated":
        p.write_bytes(data[: len(data) // 2])
    elif damage == "corrupt":
        p.write_bytes(data[:50] + bytes(b ^ 0x5A for b in data[50:60]) + data[60:])
    elif damage == "not-an-image":
        p.write_bytes(b"hello, this is text")
    else:
        p.unlink()
        m["frames"][1]["image"] = "planned/001.jpg"
        (folder / "dataset.json").write_text(json.dumps(m))
        ok, buf = cv2.imencode(".jpg", make_image(1))
        (folder / "planned/001.jpg").write_bytes(buf.tobytes()[:-200])
        p = folder / "planned/001.jpg"
    with pytest.raises(BadFrameError) as info:
        load_dataset(folder)
    assert_names(info.value, p.relative_to(folder).as_posix(), 1, "frames[1].image")
    # read_image (no loader check) refuses it too, with the same naming
    ds = load_dataset(folder, check_images=False)
    with pytest.raises(DatasetError) as info:
        read_image(ds, ds.frames[1])
    assert_names(info.value, p.relative_to(folder).as_posix(), 1, "frames[1].image")


@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_refuses_image_path_leaving_the_folder(tmp_path, how):
    m = make_manifest()
    outside = tmp_path / "outside.png"
    cv2.imwrite(str(outside), make_image(0))
    folder = write_raw(tmp_path / "bad", m, make_images(m))
    if how == "absolute":
        m["frames"][3]["image"] = str(outside)
    elif how == "dotdot":
        m["frames"][3]["image"] = "actual/../../outside.png"
    else:
        (folder / "actual/link.png").symlink_to(outside)
        m["frames"][3]["image"] = "actual/link.png"
    (folder / "dataset.json").write_text(json.dumps(m))
    for check in (True, False):  # refused even when images are not opened
        with pytest.raises(DatasetError) as info:
            load_dataset(folder, check_images=check)
        assert_names(info.value, "dataset.json", 3, "frames[3].image")
        assert not isinstance(info.value, BadFrameError)


def test_accepts_dotdot_that_stays_inside(tmp_path):
    m = make_manifest()
    m["frames"][0]["image"] = "nodir/../planned/000.png"  # 'nodir' need not exist
    ds = load_dataset(write_raw(tmp_path / "ok", m, make_images(make_manifest())))
    assert ds.frames[0].image == "nodir/../planned/000.png"
    assert ds.image_path(ds.frames[0]) == ds.root / "planned/000.png"
    np.testing.assert_array_equal(read_image(ds, ds.frames[0]), make_image(0))


def test_refuses_frame_without_image_and_joints(tmp_path):
    m = make_manifest()
    m["frames"][5]["image"] = None
    del m["frames"][5]["joints"]
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", 5, "frames[5].image")
    assert "neither an image nor joints" in str(e)


def test_refuses_unknown_target_shape(tmp_path):
    m = make_manifest()
    m["target"]["shape"] = "cube"
    assert_names(refused(tmp_path, m), "dataset.json", None, "target.shape")


@pytest.mark.parametrize("radius", [0.0, -3.0])
def test_refuses_non_positive_radius(tmp_path, radius):
    m = make_manifest()
    m["target"]["radius"] = radius
    assert_names(refused(tmp_path, m), "dataset.json", None, "target.radius")


@pytest.mark.parametrize("key", ["A0", "z0"])
def test_refuses_non_positive_area_law(tmp_path, key):
    m = make_manifest()
    m["target"]["area_law"][key] = 0.0
    assert_names(refused(tmp_path, m), "dataset.json", None, f"target.area_law.{key}")


@pytest.mark.parametrize("where", ["missing", "dotdot", "absolute", "symlink"])
def test_refuses_urdf_missing_or_outside(tmp_path, where):
    m = make_manifest()
    (tmp_path / "r.urdf").write_bytes(URDF)
    folder = write_raw(tmp_path / "bad", m, make_images(m))
    urdf = {"missing": "robot.urdf", "dotdot": "../r.urdf", "absolute": str(tmp_path / "r.urdf")}.get(where, "l.urdf")
    if where == "symlink":
        (folder / "l.urdf").symlink_to(tmp_path / "r.urdf")
    m["robot"] = {"urdf": urdf, "tip": "tool"}
    (folder / "dataset.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError) as info:
        load_dataset(folder)
    assert_names(info.value, "dataset.json", None, "robot.urdf")


def test_refuses_urdf_without_tip(tmp_path):
    m = make_manifest()
    m["robot"] = {"urdf": "r.urdf"}
    folder = write_raw(tmp_path / "bad", m, make_images(m))
    (folder / "r.urdf").write_bytes(URDF)
    with pytest.raises(DatasetError) as info:
        load_dataset(folder)
    assert_names(info.value, "dataset.json", None, "robot.tip")


def test_refuses_joint_count_not_matching_dh(tmp_path):
    m = make_manifest()
    m["frames"][3]["joints"] = m["frames"][3]["joints"][:5]
    e = refused(tmp_path, m)
    assert_names(e, "dataset.json", 3, "frames[3].joints")
    assert str(e) == "dataset.json: frames[3] (actual, point 0): field 'joints': expected 6 numbers (one per robot.dh row), got 5"


def test_refuses_joint_counts_disagreeing_among_frames_for_urdf(tmp_path):
    m = make_manifest()
    m["robot"] = {"urdf": "r.urdf", "tip": "tool"}
    m["frames"][2]["joints"] = [0.0] * 7
    folder = write_raw(tmp_path / "bad", m, make_images(m))
    (folder / "r.urdf").write_bytes(URDF)
    with pytest.raises(DatasetError) as info:
        load_dataset(folder)
    assert_names(info.value, "dataset.json", 2, "frames[2].joints")
    assert "frames[0]" in str(info.value)


# --------------------------------------------------------------------------- warnings and dropping


def test_unpaired_points_warn(tmp_path):
    m = make_manifest()
    del m["frames"][5]  # actual point 2 missing: planned point 2 unpaired
    folder = write_raw(tmp_path / "w", m, make_images(make_manifest()))
    with pytest.warns(DatasetWarning, match="unpaired") as rec:
        ds = load_dataset(folder)
    assert len(ds.warnings) == 1 and "point(s) 2" in ds.warnings[0] and "planned" in ds.warnings[0]
    assert str(rec[0].message) == ds.warnings[0]
    assert [p.point for p, _ in ds.pairs()] == [0, 1]
    assert len(ds.frames) == 5


def test_on_bad_frame_drop_keeps_the_rest(tmp_path):
    m = make_manifest()
    m["frames"][1]["joints"][0] = float("nan")
    folder = write_raw(tmp_path / "drop", m, make_images(m))
    (folder / "actual/002.png").write_bytes(b"")  # frame 5: empty image
    with pytest.warns(DatasetWarning):
        ds = load_dataset(folder, on_bad_frame="drop")
    # frame 1 keeps its image for the camera but loses its NaN joints
    assert [f.index for f in ds.frames] == [0, 1, 2, 3, 4]
    assert ds.frames[1].joints is None and ds.frames[1].image is not None
    assert [i for i, _ in ds.rejected_joints] == [1]
    assert "frames[1]" in ds.rejected_joints[0][1] and "joints" in ds.rejected_joints[0][1]
    assert "NaN" in ds.rejected_joints[0][1]
    assert [i for i, _ in ds.rejected_frames] == [5]
    assert "actual/002.png" in ds.rejected_frames[0][1] and "empty" in ds.rejected_frames[0][1]
    assert [p.point for p, _ in ds.pairs()] == [0, 1]  # point 2 has no actual frame: unpaired
    assert any("unpaired" in w for w in ds.warnings)
    with pytest.raises(ValueError):
        load_dataset(folder, on_bad_frame="ignore")


def test_nan_joints_without_an_image_drop_the_frame(tmp_path):
    m = make_manifest()
    m["frames"][1]["joints"][0] = float("nan")
    m["frames"][1]["image"] = None
    folder = write_raw(tmp_path / "drop", m, make_images(m))
    with pytest.warns(DatasetWarning):
        ds = load_dataset(folder, on_bad_frame="drop")
    assert [i for i, _ in ds.rejected_frames] == [1] and not ds.rejected_joints
    assert 1 not in [f.index for f in ds.frames]


def test_drop_does_not_excuse_structural_errors(tmp_path):
    m = make_manifest()
    m["frames"][1]["session"] = "elsewhere"
    assert_names(refused(tmp_path, m, on_bad_frame="drop"), "dataset.json", 1, "frames[1].session")


# --------------------------------------------------------------------------- loading is read-only


def test_loading_does_not_modify_the_folder(valid):
    before = tree_hash(valid)
    listing = sorted(os.listdir(valid))
    ds = load_dataset(valid)
    for f in ds.frames:
        read_image(ds, f)
    manifest_from_dataset(ds)
    assert tree_hash(valid) == before and sorted(os.listdir(valid)) == listing


# --------------------------------------------------------------------------- writing


def test_write_then_load_round_trip(tmp_path):
    m = make_manifest()
    m["camera"]["K"] = np.array(m["camera"]["K"])  # numpy arrays are accepted
    m["frames"][0]["joints"] = np.array([0.1, 1 / 3, np.pi, -2e-17, 1.2345678901234567, 0.0])
    m["frames"][0]["x-exposure_ms"] = 4  # extension keys are kept
    images = make_images(make_manifest())
    truth = {
        "T_planned_actual": np.array([[0.0, -1, 0, -10], [1, 0, 0, -60], [0, 0, 1, 0], [0, 0, 0, 1]]),
        "joints_true": {"planned": np.zeros((3, 6)), "actual": np.ones((3, 6))},
        "seed": 7,
    }
    out = write_dataset(tmp_path / "w", m, images, truth)
    assert out == (tmp_path / "w").absolute()
    ds = load_dataset(out)
    np.testing.assert_array_equal(ds.camera.K, np.asarray(m["camera"]["K"]))
    np.testing.assert_array_equal(ds.frames[0].joints, m["frames"][0]["joints"])  # floats round-trip exactly
    np.testing.assert_array_equal(ds.grid, np.array(m["grid"]))
    assert ds.manifest["frames"][0]["x-exposure_ms"] == 4
    assert list(ds.manifest) == list(m)  # key order kept
    for f in ds.frames:
        np.testing.assert_array_equal(read_image(ds, f), images[f.image])
    t = load_truth(out)
    np.testing.assert_array_equal(t["T_planned_actual"], truth["T_planned_actual"])
    assert t["joints_true"]["actual"].shape == (3, 6) and t["seed"] == 7
    assert (out / "dataset.json").read_text().startswith('{\n "format": "basecal-dataset"')
    assert [p.name for p in tmp_path.iterdir()] == ["w"]  # no temporary leftovers

    # manifest_from_dataset round trip: same dataset back
    m2 = manifest_from_dataset(ds)
    ds2 = load_dataset(write_dataset(tmp_path / "w2", m2, images))
    assert ds2.camera == ds.camera and ds2.robot.dh == ds.robot.dh and ds2.frames == ds.frames
    assert ds2.target == ds.target and ds2.noise == ds.noise
    np.testing.assert_array_equal(ds2.grid, ds.grid)


def test_write_is_deterministic(tmp_path):
    m = make_manifest()
    images = make_images(m)
    images["planned/000.png"] = make_image(0, np.uint16)
    a = write_dataset(tmp_path / "a", m, images, {"T_planned_actual": np.eye(4)})
    b = write_dataset(tmp_path / "b", copy.deepcopy(m), images, {"T_planned_actual": np.eye(4)})
    ha = {k: v[0] for k, v in tree_hash(a).items()}
    assert ha == {k: v[0] for k, v in tree_hash(b).items()}
    assert len(ha) == 8


def test_write_validation_failure_leaves_nothing(tmp_path):
    m = make_manifest()
    m["frames"][2]["joints"] = [0.0] * 5
    with pytest.raises(DatasetError) as info:
        write_dataset(tmp_path / "parent" / "w", m, make_images(m))
    assert_names(info.value, "dataset.json", 2, "frames[2].joints")
    assert not (tmp_path / "parent").exists()
    # an image of the wrong size, or a referenced image not given, is refused the same way
    images = make_images(make_manifest())
    images["actual/000.png"] = np.zeros((H + 1, W), np.uint8)
    with pytest.raises(BadFrameError):
        write_dataset(tmp_path / "w", make_manifest(), images)
    del images["actual/000.png"]
    with pytest.raises(BadFrameError) as info:
        write_dataset(tmp_path / "w", make_manifest(), images)
    assert_names(info.value, "actual/000.png", 3, "frames[3].image")
    with pytest.raises(DatasetError):
        write_dataset(tmp_path / "w", make_manifest(), make_images(m), {"T_planned_actual": np.ones((4, 4))})
    assert list(tmp_path.iterdir()) == []


def test_write_refuses_existing_folder_unless_overwrite(tmp_path):
    m = make_manifest()
    images = make_images(m)
    out = write_dataset(tmp_path / "w", m, images)
    with pytest.raises(FileExistsError):
        write_dataset(out, m, images)
    m["name"] = "second"
    write_dataset(out, m, images, overwrite=True)
    assert load_dataset(out).name == "second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "notes.txt").write_text("keep")
    with pytest.raises(FileExistsError):
        write_dataset(tmp_path / "precious", m, images, overwrite=True)
    assert (tmp_path / "precious" / "notes.txt").read_text() == "keep"


def test_write_urdf_robot_with_files(tmp_path):
    m = make_manifest()
    m["robot"] = {"urdf": "robot/r.urdf", "tip": "tool"}
    with pytest.raises(DatasetError) as info:
        write_dataset(tmp_path / "u", m, make_images(m))
    assert_names(info.value, "dataset.json", None, "robot.urdf")
    ds = load_dataset(write_dataset(tmp_path / "u", m, make_images(m), files={"robot/r.urdf": URDF}))
    assert ds.robot.tip == "tool"
    m["robot"]["tip"] = "hand"
    with pytest.raises(DatasetError) as info:
        write_dataset(tmp_path / "u2", m, make_images(m), files={"robot/r.urdf": URDF})
    assert_names(info.value, "dataset.json", None, "robot.tip")


# --------------------------------------------------------------------------- misc


def test_validate_manifest_and_pickled_error(tmp_path):
    ds = validate_manifest(make_manifest(), tmp_path)
    assert len(ds.pairs()) == 3
    m = make_manifest()
    m["frames"][0]["session"] = "x"
    with pytest.raises(DatasetError) as info:
        validate_manifest(m)
    e = pickle.loads(pickle.dumps(info.value))
    assert type(e) is DatasetError and e.field == "frames[0].session" and str(e) == str(info.value)


def test_load_truth_refuses_bad_truth(tmp_path):
    (tmp_path / "truth.json").write_text(json.dumps({"T_planned_actual": [[1, 0], [0, 1]]}))
    with pytest.raises(DatasetError) as info:
        load_truth(tmp_path)
    assert_names(info.value, "truth.json", None, "T_planned_actual")


def test_rotation_written_with_few_decimals_is_accepted_and_noted(tmp_path):
    """Other tools write transforms with 3-4 decimals: accepted, re-orthonormalised, noted."""
    from cameras.transforms import euler_zyx_to_R, is_rigid

    R = euler_zyx_to_R([0.3, 0.02, -0.015]) @ np.diag([1.0, -1.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.round(R, 4)
    T[:3, 3] = [270.0, 0.0, 900.0]
    assert not is_rigid(T)  # not to the strict tolerance
    m = make_manifest()
    m["camera"]["T_base_camera"] = T.tolist()
    folder = write_raw(tmp_path / "ds", m, make_images(m))
    with pytest.warns(Warning):
        ds = load_dataset(folder)
    assert is_rigid(ds.camera.T_base_camera)
    assert np.abs(ds.camera.T_base_camera[:3, :3] - R).max() < 1e-4
    assert any("camera.T_base_camera" in w and "nearest rotation" in w for w in ds.warnings)

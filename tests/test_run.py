"""``pipeline.run.run_pipeline`` on bad copies of the embedded demo dataset.

Every test copies ``datasets/demo`` into pytest's ``tmp_path`` and breaks the
copy (an image, the manifest); the demo folder itself is never written to
(checked by a module fixture). A frame-local problem must leave the frame in
``frames_rejected`` with a reason naming the file / frame / cause, and the
estimate must come from the remaining frames; a dataset that cannot give an
estimate must fail with a ``RunError`` / ``DatasetError`` saying why.
"""

from __future__ import annotations

import builtins
import hashlib
import io
import json
import os
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from cameras.transforms import rotation_angle
from pipeline.vision.blobs import BlobParams
from pipeline.io.dataset import DatasetError, DatasetWarning, load_truth
from pipeline.run import RunError, run_pipeline, write_result

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "datasets" / "demo"

#: Frames and grid points of the demo dataset.
N_POINTS = 18
N_FRAMES = 2 * N_POINTS
#: Fused / encoder estimate from the (remaining) demo frames against truth.json.
FUSED_MAX_TRANSLATION_ERROR_MM = 0.3
FUSED_MAX_ROTATION_ERROR_DEG = 0.05
#: Camera-only estimate against truth.json.
CAMERA_MAX_TRANSLATION_ERROR_MM = 3.0
CAMERA_MAX_ROTATION_ERROR_DEG = 0.5
#: Noise of the synthetic background used to blank an image (grey levels, 8 bit).
BLANK_NOISE_STD = 2.6
#: A pixel brighter than background + this fraction of (peak - background) is "the blob".
BLOB_LEVEL_FRACTION = 0.5
#: Margin (px) kept around the blob when it is cut out and pasted elsewhere.
BLOB_PATCH_MARGIN_PX = 8


# --------------------------------------------------------------------------- helpers


def _tree_hash(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module", autouse=True)
def _demo_untouched():
    before = _tree_hash(DEMO)
    yield
    assert _tree_hash(DEMO) == before, "datasets/demo was modified by the tests"


@pytest.fixture(scope="module")
def truth() -> np.ndarray:
    return np.asarray(load_truth(DEMO)["T_planned_actual"], float)


@pytest.fixture
def ds(tmp_path) -> Path:
    """A fresh copy of the demo dataset."""
    return Path(shutil.copytree(DEMO, tmp_path / "ds"))


def _manifest(d: Path) -> dict:
    return json.loads((d / "dataset.json").read_text())


def _save_manifest(d: Path, m: dict) -> None:
    (d / "dataset.json").write_text(json.dumps(m, indent=1))  # json writes NaN as `NaN`


def _frame(d: Path, session: str, point: int) -> tuple[int, dict]:
    for i, f in enumerate(_manifest(d)["frames"]):
        if f["session"] == session and f["point"] == point:
            return i, f
    raise KeyError((session, point))


def _keep_points(d: Path, points) -> None:
    m = _manifest(d)
    m["frames"] = [f for f in m["frames"] if f["point"] in set(points)]
    _save_manifest(d, m)


def _read(d: Path, rel: str) -> np.ndarray:
    img = cv2.imread(str(d / rel), cv2.IMREAD_UNCHANGED)
    assert img is not None, rel
    return img


def _write(d: Path, rel: str, img: np.ndarray) -> None:
    assert cv2.imwrite(str(d / rel), img), rel


def _blob_mask(img: np.ndarray) -> np.ndarray:
    bg = float(np.median(img))
    return img > bg + BLOB_LEVEL_FRACTION * (float(img.max()) - bg)


def _run(d: Path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        return run_pipeline(d, **kw)


def _errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    T = np.asarray(T, float)
    dt = float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
    dr = float(np.degrees(rotation_angle(T[:3, :3] @ T_true[:3, :3].T)))
    return dt, dr


def _rejected(result, index: int) -> dict:
    hits = [r for r in result.frames_rejected if r["frame"] == index]
    assert len(hits) == 1, f"frame {index} not (once) in frames_rejected: {result.frames_rejected}"
    used = {f["frame"]: f for f in result.frames_used}
    if hits[0]["sensor"] == "all":
        assert index not in used
    elif hits[0]["sensor"] == "camera":  # only the image was refused: the joints still count
        assert not used[index]["camera"] and used[index]["encoders"]
    else:  # only the joints were refused: the image still counts
        assert hits[0]["sensor"] == "encoders"
        assert used[index]["camera"] and not used[index]["encoders"]
    return hits[0]


def _assert_rest_ok(result, truth, *, camera_pairs: int, encoder_pairs: int) -> None:
    """All three sensors ran on the remaining frames and the fused estimate is accurate."""
    assert set(result.sensors) == {"camera", "encoders", "fused"}, result.warnings
    assert result.sensors["camera"]["n_pairs"] == camera_pairs
    assert result.sensors["encoders"]["n_pairs"] == encoder_pairs
    assert result.sensors["fused"]["n_updates"] == camera_pairs + encoder_pairs
    assert len(result.online) == camera_pairs + encoder_pairs
    dt, dr = _errors(result.sensors["fused"]["T_planned_actual"], truth)
    assert dt < FUSED_MAX_TRANSLATION_ERROR_MM and dr < FUSED_MAX_ROTATION_ERROR_DEG, (dt, dr)
    dt, dr = _errors(result.sensors["camera"]["T_planned_actual"], truth)
    assert dt < CAMERA_MAX_TRANSLATION_ERROR_MM and dr < CAMERA_MAX_ROTATION_ERROR_DEG, (dt, dr)
    used = {f["frame"] for f in result.frames_used}
    dropped = {r["frame"] for r in result.frames_rejected if r["sensor"] == "all"}
    assert len(used) + len(dropped) == N_FRAMES and not used & dropped


# --------------------------------------------------------------------------- unreadable images


@pytest.mark.parametrize("kind", ["random_bytes", "png_header_then_random"])
def test_corrupt_image_rejected(ds, truth, kind):
    i, f = _frame(ds, "planned", 3)
    path = ds / f["image"]
    rng = np.random.default_rng(1)
    junk = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    path.write_bytes(junk if kind == "random_bytes" else path.read_bytes()[:33] + junk)
    r = _run(ds)
    reason = _rejected(r, i)["reason"]
    assert f["image"] in reason and f"frames[{i}]" in reason and "image" in reason
    assert ("not a PNG" in reason) if kind == "random_bytes" else ("corrupt" in reason), reason
    # only the camera loses the frame: its joints still count
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS)


def test_empty_image_rejected(ds, truth):
    i, f = _frame(ds, "actual", 5)
    (ds / f["image"]).write_bytes(b"")
    r = _run(ds)
    reason = _rejected(r, i)["reason"]
    assert f["image"] in reason and f"frames[{i}]" in reason and "empty file" in reason
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS)


def test_truncated_image_rejected(ds, truth):
    i, f = _frame(ds, "planned", 7)
    data = (ds / f["image"]).read_bytes()
    (ds / f["image"]).write_bytes(data[: len(data) // 2])
    r = _run(ds)
    reason = _rejected(r, i)["reason"]
    assert f["image"] in reason and f"frames[{i}]" in reason
    assert "truncated" in reason.lower() or "corrupt" in reason.lower(), reason
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS)


def test_three_unreadable_images_rejected_together(ds, truth):
    bad = [_frame(ds, "planned", 1), _frame(ds, "actual", 2), _frame(ds, "actual", 9)]
    (ds / bad[0][1]["image"]).write_bytes(np.random.default_rng(2).bytes(1000))
    (ds / bad[1][1]["image"]).write_bytes(b"")
    data = (ds / bad[2][1]["image"]).read_bytes()
    (ds / bad[2][1]["image"]).write_bytes(data[: len(data) // 2])
    r = _run(ds)
    assert sorted(x["frame"] for x in r.frames_rejected) == sorted(i for i, _ in bad)
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 3, encoder_pairs=N_POINTS)


def test_wrong_image_size_rejected(ds, truth):
    i, f = _frame(ds, "actual", 4)
    img = _read(ds, f["image"])
    _write(ds, f["image"], cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA))
    r = _run(ds)
    reason = _rejected(r, i)["reason"]
    assert f["image"] in reason and f"frames[{i}]" in reason
    assert "320x240" in reason and "640x480" in reason and "camera.image_size" in reason, reason
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS)


def test_missing_image_rejected(ds, truth):
    i, f = _frame(ds, "planned", 12)
    (ds / f["image"]).unlink()
    r = _run(ds)
    reason = _rejected(r, i)["reason"]
    assert f["image"] in reason and f"frames[{i}]" in reason and "no such file" in reason, reason
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS)


# --------------------------------------------------------------------------- images without a usable target
# (the image is readable: only the camera loses the frame, its joints still count)


def test_target_absent_rejected(ds, truth):
    i, f = _frame(ds, "planned", 6)
    img = _read(ds, f["image"])
    rng = np.random.default_rng(3)
    blank = rng.normal(float(np.median(img)), BLANK_NOISE_STD, img.shape)
    _write(ds, f["image"], np.clip(np.round(blank), 0, 255).astype(img.dtype))
    r = _run(ds)
    reason = _rejected(r, i)["reason"]
    assert "no_target" in reason or "low_contrast" in reason, reason
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS)


def test_target_at_border_rejected(ds, truth):
    i, f = _frame(ds, "actual", 8)
    img = _read(ds, f["image"])
    u_centre = int(round(np.nonzero(_blob_mask(img))[1].mean()))
    rolled = np.roll(img, -u_centre, axis=1)  # the blob's centre now sits at column 0
    assert _blob_mask(rolled)[:, 0].any()
    _write(ds, f["image"], rolled)
    r = _run(ds)
    reason = _rejected(r, i)["reason"]
    assert "touches_border" in reason, reason
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS)


def test_two_bright_blobs_rejected_as_ambiguous(ds, truth):
    i, f = _frame(ds, "planned", 10)
    img = _read(ds, f["image"])
    vs, us = np.nonzero(_blob_mask(img))
    m = BLOB_PATCH_MARGIN_PX
    v0, v1, u0, u1 = vs.min() - m, vs.max() + m + 1, us.min() - m, us.max() + m + 1
    patch = img[v0:v1, u0:u1].copy()
    h, w = img.shape[:2]
    # paste the copy in the image quadrant farthest from the blob
    tv = 40 if v0 > h // 2 else h - 40 - patch.shape[0]
    tu = 40 if u0 > w // 2 else w - 40 - patch.shape[1]
    img[tv:tv + patch.shape[0], tu:tu + patch.shape[1]] = patch
    _write(ds, f["image"], img)
    r = _run(ds)
    reason = _rejected(r, i)["reason"]
    assert "ambiguous" in reason, reason
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS)


def test_saturated_blob(ds, truth):
    i, f = _frame(ds, "actual", 13)
    img = _read(ds, f["image"])
    img[_blob_mask(img)] = np.iinfo(img.dtype).max
    _write(ds, f["image"], img)
    r = _run(ds)
    if BlobParams().reject_saturated:  # the default of pipeline.vision.blobs, used by run_pipeline
        reason = _rejected(r, i)["reason"]
        assert "saturated" in reason, reason
        _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS)
    else:
        assert i not in {x["frame"] for x in r.frames_rejected}
        _assert_rest_ok(r, truth, camera_pairs=N_POINTS, encoder_pairs=N_POINTS)


# --------------------------------------------------------------------------- manifest problems


def test_nan_joints_rejected(ds, truth):
    m = _manifest(ds)
    i1, _ = _frame(ds, "planned", 2)
    i2, _ = _frame(ds, "actual", 11)
    m["frames"][i1]["joints"][1] = float("nan")
    m["frames"][i2]["joints"][4] = float("nan")
    _save_manifest(ds, m)
    assert "NaN" in (ds / "dataset.json").read_text()
    r = _run(ds)
    for i in (i1, i2):
        reason = _rejected(r, i)["reason"]
        assert f"frames[{i}]" in reason and "joints" in reason and "NaN" in reason, reason
    # the frames keep their images: only the encoders lose them
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS, encoder_pairs=N_POINTS - 2)
    dt, dr = _errors(r.sensors["encoders"]["T_planned_actual"], truth)
    assert dt < FUSED_MAX_TRANSLATION_ERROR_MM and dr < FUSED_MAX_ROTATION_ERROR_DEG


def test_a_frame_the_loader_drops_is_reported_as_written(ds, truth):
    """NaN joints and no image: the loader drops the frame; the run reports it (sensor "all") with its
    session, point and image as the manifest gives them, though the run's dataset keeps no frames list."""
    m = _manifest(ds)
    i, f = _frame(ds, "actual", 4)
    m["frames"][i]["joints"][2] = float("nan")
    m["frames"][i]["image"] = None
    _save_manifest(ds, m)
    r = _run(ds)
    hit = _rejected(r, i)
    assert hit["sensor"] == "all" and (hit["session"], hit["point"], hit["image"]) == ("actual", 4, None)
    assert f"frames[{i}]" in hit["reason"]
    assert "frames" not in r.ds.manifest and "grid" not in r.ds.manifest and len(r.ds.frames) == N_FRAMES - 1
    assert r.ds.manifest["name"] == m["name"]
    _assert_rest_ok(r, truth, camera_pairs=N_POINTS - 1, encoder_pairs=N_POINTS - 1)


def test_fewer_than_three_pairs_fails(ds):
    _keep_points(ds, [0, 4])
    with pytest.raises(RunError) as ei:
        _run(ds)
    msg = str(ei.value)
    assert "at least 3" in msg
    for sensor in ("camera", "encoders", "fused"):  # every sensor says why
        assert f"{sensor}: only 2" in msg, msg


def test_fewer_than_three_pairs_after_rejections_fails(ds):
    _keep_points(ds, [0, 4, 8])
    _, f = _frame(ds, "planned", 4)
    (ds / f["image"]).write_bytes(b"")
    with pytest.raises(RunError, match="at least 3") as ei:
        _run(ds)
    assert "1 frame(s) rejected" in str(ei.value)


def _collinear_points(d: Path) -> list[int]:
    grid = np.asarray(_manifest(d)["grid"], float)
    pts = [k for k, p in enumerate(grid) if p[1] == -80.0 and p[2] == 100.0]
    assert len(pts) == 3
    return pts


def test_collinear_grid_fails(ds):
    _keep_points(ds, _collinear_points(ds))
    with pytest.raises(RunError) as ei:
        _run(ds)
    msg = str(ei.value)
    # each sensor, the noisy camera and the fused pool included, refuses the line
    for sensor in ("camera", "encoders", "fused"):
        part = next(p for p in msg.split("; ") if p.startswith(f"{sensor}:"))
        assert "collinear" in part or "degenerate" in part, msg


@pytest.mark.parametrize("sensors", [("camera",), ("fused",)])
def test_collinear_grid_fails_per_sensor(ds, sensors):
    _keep_points(ds, _collinear_points(ds))
    with pytest.raises(RunError, match="collinear"):
        _run(ds, sensors=sensors, reference=False)


def test_three_non_collinear_points_suffice(ds, truth):
    grid = np.asarray(_manifest(ds)["grid"], float)
    line = _collinear_points(ds)
    off = next(k for k, p in enumerate(grid) if p[1] != -80.0 and p[2] == 100.0)
    _keep_points(ds, line[:2] + [off])
    r = _run(ds, reference=False)
    assert set(r.sensors) == {"camera", "encoders", "fused"}, r.warnings
    dt, dr = _errors(r.sensors["encoders"]["T_planned_actual"], truth)
    assert dt < CAMERA_MAX_TRANSLATION_ERROR_MM and dr < CAMERA_MAX_ROTATION_ERROR_DEG


def test_unknown_session_fails(ds):
    m = _manifest(ds)
    m["frames"][5]["session"] = "somewhere"
    _save_manifest(ds, m)
    with pytest.raises(DatasetError) as ei:
        _run(ds)
    e = ei.value
    assert e.frame == 5 and e.field == "frames[5].session" and e.file == "dataset.json"
    assert "frames[5]" in str(e) and "session" in str(e) and "'somewhere'" in str(e)


def test_bad_options_fail(ds):
    with pytest.raises(RunError, match="unknown sensor"):
        run_pipeline(ds, sensors=("lidar",))
    with pytest.raises(RunError, match="no sensor"):
        run_pipeline(ds, sensors=())
    with pytest.raises(RunError, match="unknown depth model"):
        run_pipeline(ds, depth="sonar")


# --------------------------------------------------------------------------- truth.json and result.json


def test_never_reads_truth(ds, tmp_path, monkeypatch):
    opened: list[str] = []

    def spy(fn):
        def wrapped(file, *a, **kw):
            if isinstance(file, (str, bytes, os.PathLike)) and os.path.basename(os.fsdecode(file)) == "truth.json":
                opened.append(os.fsdecode(file))
            return fn(file, *a, **kw)
        return wrapped

    for mod, name in ((builtins, "open"), (io, "open"), (os, "open")):
        monkeypatch.setattr(mod, name, spy(getattr(mod, name)))
    with_truth = _run(ds)
    monkeypatch.undo()
    assert opened == []

    no_truth = Path(shutil.copytree(ds, tmp_path / "no_truth"))
    (no_truth / "truth.json").unlink()
    without = _run(no_truth)
    assert json.dumps(with_truth.sensors) == json.dumps(without.sensors)
    assert json.dumps(with_truth.online) == json.dumps(without.online)
    assert with_truth.frames_used == without.frames_used


def test_write_result_is_atomic(ds, tmp_path, monkeypatch):
    r = _run(ds, sensors=("encoders",), reference=False)
    out = tmp_path / "out"
    path = write_result(r, out)
    assert path == out / "result.json" and sorted(os.listdir(out)) == ["result.json"]
    first = path.read_bytes()
    assert json.loads(first)["source"] == "encoders"

    def boom(*a, **kw):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)  # a failure before the rename
    with pytest.raises(OSError, match="disk full"):
        write_result(r, out)
    assert path.read_bytes() == first  # the old result is intact
    assert sorted(os.listdir(out)) == ["result.json"]  # and no temporary file is left


# --------------------------------------------------------------------------- self-calibration and fusion


@pytest.mark.parametrize("depth", ["silhouette", "area-law"])
def test_self_calibration_fixes_a_wrong_depth_scale(ds, truth, depth):
    """A manifest whose radius / area law is 5 % off biases the camera; --self-calibrate removes it."""
    m = _manifest(ds)
    m["target"]["radius"] *= 1.05
    m["target"]["area_law"]["A0"] *= 1.05**2
    _save_manifest(ds, m)
    off = run_pipeline(ds, sensors=("camera",), depth=depth)
    cal = run_pipeline(ds, sensors=("camera",), depth=depth, self_calibrate=True)
    e_off, _ = _errors(off.sensors["camera"]["T_planned_actual"], truth)
    e_cal, _ = _errors(cal.sensors["camera"]["T_planned_actual"], truth)
    assert "self-calibrated" in json.dumps(cal.area_law)
    assert e_cal < e_off
    if depth == "silhouette":
        assert abs(cal.area_law["target_radius_mm"] / m["target"]["radius"] - 1 / 1.05) < 0.02


def test_fused_beats_each_sensor_on_the_demo(ds, truth):
    r = run_pipeline(ds)
    err = {k: _errors(v["T_planned_actual"], truth) for k, v in r.sensors.items()}
    assert err["fused"][0] < min(err["camera"][0], err["encoders"][0]), err
    assert err["fused"][1] < min(err["camera"][1], err["encoders"][1]), err
    # and agrees with the batch weighted estimate on all the data
    assert max(r.sensors["fused"]["batch_difference_sigma"]) < 0.1


def test_wrong_image_early_is_left_out_of_the_fusion(ds, truth):
    """A target image of the wrong place (40 px off) early in the run is an outlier the filter leaves out."""
    i, f = _frame(ds, "planned", 3)
    img = _read(ds, f["image"])
    _write(ds, f["image"], np.roll(img, 40, axis=1))
    r = run_pipeline(ds)
    assert [(g["sensor"], g["point"]) for g in r.sensors["fused"]["gated"]] == [("camera", 3)]
    assert any("outlier" in w for w in r.warnings)
    dt, dr = _errors(r.sensors["fused"]["T_planned_actual"], truth)
    assert dt < FUSED_MAX_TRANSLATION_ERROR_MM and dr < FUSED_MAX_ROTATION_ERROR_DEG
    assert max(r.sensors["fused"]["batch_difference_sigma"]) < 0.1


def test_dh_rows_with_extra_keys_and_null_offset(ds, truth):
    m = _manifest(ds)
    for k, row in enumerate(m["robot"]["dh"]):
        row["name"] = f"j{k + 1}"  # robot.dh[].name: the optional joint label
    m["robot"]["dh"][0]["offset"] = None
    _save_manifest(ds, m)
    r = run_pipeline(ds)
    dt, dr = _errors(r.sensors["encoders"]["T_planned_actual"], truth)
    assert dt < FUSED_MAX_TRANSLATION_ERROR_MM


def test_result_json_is_world_readable(ds, tmp_path):
    import stat

    path = write_result(run_pipeline(ds, sensors=("encoders",)), tmp_path / "o")
    mode = stat.S_IMODE(path.stat().st_mode)
    assert mode & stat.S_IRGRP and mode & stat.S_IROTH
